import math

import numpy as np
import pytest

from bevkit.control import (
    Control,
    ControllerConfig,
    Creeper,
    KinematicBicycle,
    PIDController,
    VehicleConfig,
    WaypointController,
    along_path,
    crawl_waypoints,
    pursuit_steer,
    waypoints_from_trajectory,
)

DT = 0.1  # [s]


# --- PID -------------------------------------------------------------------------------

def test_pid_constant_error_converges_to_p_plus_i():
    pid = PIDController(kp=2.0, ki=0.5, kd=1.0, window=5)
    outs = [pid.step(3.0) for _ in range(10)]
    assert outs[-1] == pytest.approx(2.0 * 3.0 + 0.5 * 3.0)
    # The first step already has a mean (3.0) but no derivative.
    assert outs[0] == pytest.approx(7.5)


def test_pid_window_forgets_old_errors_and_derivative():
    pid = PIDController(kp=0.0, ki=1.0, kd=0.0, window=3)
    for e in (100.0, 1.0, 1.0, 1.0):
        out = pid.step(e)
    assert out == pytest.approx(1.0)  # the 100 fell out of the window
    d = PIDController(kp=0.0, ki=0.0, kd=1.0)
    d.step(1.0)
    assert d.step(4.0) == pytest.approx(3.0)


def test_pid_reset_clears_history():
    pid = PIDController(kp=0.0, ki=1.0, kd=1.0, window=20)
    for _ in range(20):
        pid.step(5.0)
    pid.reset()
    assert pid.step(1.0) == pytest.approx(1.0)  # mean of [1], no derivative


# --- config / records ------------------------------------------------------------------

def test_config_defaults_and_validation():
    c = ControllerConfig()
    assert (c.speed_kp, c.speed_ki, c.speed_kd, c.speed_window) == (5.0, 0.5, 1.0, 20)
    assert (c.turn_kp, c.turn_ki, c.turn_kd, c.turn_window) == (0.9, 0.75, 0.3, 20)
    with pytest.raises(ValueError):
        ControllerConfig(max_throttle=1.5)
    with pytest.raises(ValueError):
        ControllerConfig(brake_ratio=0.9)
    with pytest.raises(ValueError):
        ControllerConfig(waypoint_dt=0.0)
    assert c.lateral == "pid"
    with pytest.raises(ValueError, match="lateral"):
        ControllerConfig(lateral="stanley")
    with pytest.raises(ValueError):
        VehicleConfig(wheelbase=-1.0)
    with pytest.raises(ValueError):
        Control(steer=1.5, throttle=0.0, brake=0.0)


# --- controller ------------------------------------------------------------------------

def straight(spacing: float, n: int = 4) -> np.ndarray:
    return np.stack([spacing * np.arange(1, n + 1), np.zeros(n)], axis=-1)


def test_controller_accelerates_towards_straight_waypoints():
    ctl = WaypointController()
    c = ctl.control(straight(5.0), speed=0.0)  # desired 10 m/s
    assert c.throttle > 0.0
    assert c.throttle <= ControllerConfig().max_throttle
    assert c.brake == 0.0
    assert c.steer == pytest.approx(0.0, abs=1e-9)


def test_controller_brakes_on_standing_waypoints():
    c = WaypointController().control(np.zeros((4, 2)), speed=3.0)
    assert c.brake == 1.0
    assert c.throttle == 0.0


def test_brakes_is_the_controllers_rule_for_a_batch():
    from bevkit.control import brakes

    wps = np.stack([np.zeros((4, 2)), straight(2.0), straight(2.0), straight(5.0)])  # desired 0, 4, 4, 10 m/s
    speeds = np.array([3.0, 10.0, 4.2, 9.0])
    assert brakes(wps, speeds).tolist() == [True, True, False, False]
    assert [WaypointController().control(w, float(v)).brake == 1.0 for w, v in zip(wps, speeds)] == \
        brakes(wps, speeds).tolist()


def test_controller_brakes_when_much_faster_than_desired():
    c = WaypointController().control(straight(2.0), speed=10.0)  # desired 4 m/s
    assert c.brake == 1.0
    assert c.throttle == 0.0
    # Slightly above desired but within brake_ratio: no brake, no throttle either.
    c = WaypointController().control(straight(2.0), speed=4.2)
    assert c.brake == 0.0
    assert c.throttle == 0.0


def test_controller_steers_left_for_left_curve_and_right_for_right():
    s = np.linspace(3.0, 12.0, 4)
    left = np.stack([s, 0.05 * s**2], axis=-1)
    assert WaypointController().control(left, speed=5.0).steer > 0.0
    right = left * (1.0, -1.0)
    assert WaypointController().control(right, speed=5.0).steer < 0.0


def test_controller_damps_steer_when_braking():
    # Desired speed 0.1 m/s < brake_speed, car moving: brake, and half the PID's steer.
    wp = np.array([[1.0, 0.1], [1.05, 0.1], [1.1, 0.1], [1.15, 0.1]])
    c = WaypointController().control(wp, speed=5.0)
    assert c.brake == 1.0
    cfg = ControllerConfig()
    aim = 0.5 * (wp[0] + wp[1])
    undamped = PIDController(cfg.turn_kp, cfg.turn_ki, cfg.turn_kd).step(
        math.degrees(math.atan2(aim[1], aim[0])) / 90.0)
    assert undamped > 0.0
    assert c.steer == pytest.approx(0.5 * undamped)


def test_along_path_walks_the_waypoint_polyline_from_the_ego():
    wp = np.array([[2.0, 0.0], [2.0, 2.0], [2.0, 4.0]])  # [m]: ahead, then a left corner
    assert along_path(wp, 1.0) == pytest.approx([1.0, 0.0])
    assert along_path(wp, 3.0) == pytest.approx([2.0, 1.0])
    assert along_path(wp, 7.0) == pytest.approx([2.0, 5.0])  # past the end: the last line, extended
    assert along_path(np.zeros((4, 2)), 3.0) == pytest.approx([0.0, 0.0])  # standing waypoints


@pytest.mark.parametrize("radius, angle", [(8.0, 0.6), (25.0, 0.3), (-12.0, 0.5)])
def test_pursuit_steer_drives_the_bicycle_through_its_aim_point(radius, angle):
    # An aim point on the circle tangent to the heading: the bicycle, held at the pursuit steer,
    # passes through it (the centre of KinematicBicycle, not the rear axle, is what curves).
    aim = np.array([abs(radius) * math.sin(angle), radius * (1 - math.cos(angle))])
    cfg = VehicleConfig()
    steer = pursuit_steer(aim, cfg.wheelbase, cfg.max_steer)
    assert np.sign(steer) == np.sign(radius)
    car, x, y, yaw = KinematicBicycle(cfg), 0.0, 0.0, 0.0
    dist = []
    for _ in range(4000):
        x, y, yaw, _v = car.step(x, y, yaw, 5.0, Control(steer, 0.0, 0.0), 0.001)
        dist.append(math.hypot(x - aim[0], y - aim[1]))
    assert min(dist) < 0.05


def test_controller_pursuit_follows_a_tight_circle():
    r, v = 10.0, 6.0  # [m], [m/s]
    centre = np.array([0.0, r])
    ahead = v * 0.5 * np.arange(1, 5) / r  # [rad]
    ctl, car = WaypointController(ControllerConfig(lateral="pursuit")), KinematicBicycle()
    x = y = yaw = speed = 0.0
    radial = []
    for k in range(400):
        phi = math.atan2(y - centre[1], x - centre[0]) + ahead
        wp = waypoints_from_trajectory(centre + r * np.stack([np.cos(phi), np.sin(phi)], axis=-1), x, y, yaw)
        x, y, yaw, speed = car.step(x, y, yaw, speed, ctl.control(wp, speed), DT)
        radial.append(math.hypot(x - centre[0], y - centre[1]) - r)
    assert np.all(np.abs(radial[100:]) < 0.6) and abs(speed - v) < 1.0


# --- closed loop -----------------------------------------------------------------------

def run_loop(waypoints_fn, x, y, yaw, t_end):
    ctl, car = WaypointController(), KinematicBicycle()
    speed = 0.0
    log = []
    for k in range(int(round(t_end / DT))):
        wp = waypoints_from_trajectory(waypoints_fn(x, y), x, y, yaw)
        x, y, yaw, speed = car.step(x, y, yaw, speed, ctl.control(wp, speed), DT)
        log.append(((k + 1) * DT, x, y, yaw, speed))
    return np.array(log)


def test_closed_loop_straight_line_holds_speed_and_lane():
    v = 8.0  # [m/s]
    ahead = v * 0.5 * np.arange(1, 5)  # [m] waypoints 0.5 s apart

    def line(x, y):
        return np.stack([x + ahead, np.zeros(4)], axis=-1)  # the line y = 0

    log = run_loop(line, x=0.0, y=0.2, yaw=0.02, t_end=30.0)
    t, lat, speed = log[:, 0], log[:, 2], log[:, 4]
    assert np.all(np.abs(lat) < 0.5)
    assert abs(lat[-1]) < 0.05
    settled = t > 15.0
    assert np.all(np.abs(speed[settled] - v) < 1.0)
    assert speed.min() >= 0.0


def test_closed_loop_circle_stays_on_circle():
    r, v = 30.0, 6.0  # [m], [m/s]
    centre = np.array([0.0, r])  # start at the origin heading +x, circle turns left
    ahead = v * 0.5 * np.arange(1, 5) / r  # [rad] along the circle

    def circle(x, y):
        phi = math.atan2(y - centre[1], x - centre[0]) + ahead
        return centre + r * np.stack([np.cos(phi), np.sin(phi)], axis=-1)

    log = run_loop(circle, x=0.0, y=0.0, yaw=0.0, t_end=60.0)
    t = log[:, 0]
    radial = np.hypot(log[:, 1] - centre[0], log[:, 2] - centre[1]) - r
    settled = t > 10.0
    assert np.all(np.abs(radial[settled]) < 1.5)
    # It must actually have gone round (more than one lap at 6 m/s in 60 s).
    heading_change = np.unwrap(log[:, 3])[-1]
    assert heading_change > 2 * math.pi
    assert np.all(np.abs(log[settled, 4] - v) < 1.0)


# --- creeper ---------------------------------------------------------------------------

def test_creeper_crawls_after_standing_then_restarts():
    creeper = Creeper()
    flags = [creeper.update(DT, 0.0, red_light=False, blocked_ahead=False) for _ in range(300)]
    first = flags.index(True)
    assert first == 124  # the 125th step completes 12.5 s of standing
    assert flags[first:first + 5] == [True] * 5  # 0.5 s of crawl
    assert flags[first + 5] is False
    # The standing timer restarts after the crawl: next crawl 12.5 s later.
    assert flags.index(True, first + 5) == first + 5 + 124


def test_creeper_never_crawls_at_red_light_or_when_blocked():
    creeper = Creeper()
    assert not any(creeper.update(DT, 0.0, red_light=True, blocked_ahead=False) for _ in range(500))
    assert not any(creeper.update(DT, 0.0, red_light=False, blocked_ahead=True) for _ in range(500))


def test_creeper_moving_resets_timer():
    creeper = Creeper()
    flags = []
    for k in range(300):
        speed = 5.0 if k % 100 == 99 else 0.0  # moves briefly every 10 s
        flags.append(creeper.update(DT, speed, red_light=False, blocked_ahead=False))
    assert not any(flags)


def test_crawl_waypoints_imply_creep_speed():
    wp = crawl_waypoints(4.0)
    assert wp.shape == (4, 2)
    assert np.allclose(wp[:, 1], 0.0)
    assert np.all(np.diff(wp[:, 0]) > 0)
    ctl = WaypointController()
    c = ctl.control(wp, speed=0.0)
    assert c.throttle > 0.0 and c.brake == 0.0
    assert np.linalg.norm(wp[0] - wp[1]) / 0.5 == pytest.approx(4.0)


# --- bicycle ---------------------------------------------------------------------------

def test_bicycle_positive_steer_turns_left():
    car = KinematicBicycle()
    x, y, yaw, v = car.step(0.0, 0.0, 0.0, 5.0, Control(steer=0.5, throttle=0.0, brake=0.0), DT)
    assert yaw > 0.0
    for _ in range(10):
        x, y, yaw, v = car.step(x, y, yaw, v, Control(steer=0.5, throttle=0.0, brake=0.0), DT)
    assert y > 0.0  # drifted to the left
    _, _, yaw_r, _ = car.step(0.0, 0.0, 0.0, 5.0, Control(steer=-0.5, throttle=0.0, brake=0.0), DT)
    assert yaw_r < 0.0


def test_bicycle_brake_stops_and_never_reverses():
    car = KinematicBicycle()
    x, y, yaw, v = 0.0, 0.0, 0.0, 10.0
    speeds = []
    for _ in range(50):
        x, y, yaw, v = car.step(x, y, yaw, v, Control(steer=0.0, throttle=0.0, brake=1.0), DT)
        speeds.append(v)
    assert speeds[-1] == 0.0
    assert min(speeds) >= 0.0
    x_stop = x
    x, y, yaw, v = car.step(x, y, yaw, v, Control(steer=0.0, throttle=0.0, brake=1.0), DT)
    assert v == 0.0 and x == x_stop


def test_bicycle_throttle_accelerates_to_drag_limited_speed():
    car = KinematicBicycle(VehicleConfig(max_speed=100.0))
    v = 0.0
    for _ in range(2000):
        _, _, _, v = car.step(0.0, 0.0, 0.0, v, Control(steer=0.0, throttle=1.0, brake=0.0), DT)
    assert v == pytest.approx(3.0 / 0.05, rel=1e-3)  # max_accel / drag
    capped = KinematicBicycle()
    v = 0.0
    for _ in range(2000):
        _, _, _, v = capped.step(0.0, 0.0, 0.0, v, Control(steer=0.0, throttle=1.0, brake=0.0), DT)
    assert v == 30.0


def test_waypoints_from_trajectory_rotates_into_ego_frame():
    # Ego at (10, 5) heading north: a point 3 m north is 3 m ahead, 2 m west is 2 m left.
    wp = waypoints_from_trajectory(np.array([[10.0, 8.0], [8.0, 5.0]]), 10.0, 5.0, math.pi / 2)
    assert np.allclose(wp, [[3.0, 0.0], [0.0, 2.0]])
