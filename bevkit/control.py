"""Low-level control: predicted waypoints -> steer / throttle / brake, plus a toy vehicle.

The waypoint controller follows the PlanT / CarFormer agents (two windowed PIDs, one for
speed and one for heading), with one deliberate difference in sign: bevkit's ego frame
has y pointing LEFT (see bevkit.records), so a positive aim angle is a left turn and a
positive steer means steer left. CARLA's ego frame has y right, where the same formula
gives positive = right; backends that talk to CARLA must negate steer.

`KinematicBicycle` is a minimal vehicle for closed-loop tests of the controller; it is
not meant to match any simulator's dynamics.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from bevkit.records import to_ego_frame, wrap_angle

_EPS = 1e-9  # float slack when comparing accumulated times [s]


class PIDController:
    """Discrete PID whose I and D terms only see the last `window` errors.

    The integral is the mean of the window (not a running sum), so it cannot wind up
    without bound; the derivative is the difference of the last two errors (per step,
    not per second), as in TransFuser / PlanT.
    """

    def __init__(self, kp: float, ki: float, kd: float, window: int = 20) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.kp, self.ki, self.kd = float(kp), float(ki), float(kd)
        self._errors: deque[float] = deque(maxlen=int(window))

    def step(self, error: float) -> float:
        self._errors.append(float(error))
        integral = sum(self._errors) / len(self._errors)
        # A derivative needs two samples; the first step has none.
        derivative = self._errors[-1] - self._errors[-2] if len(self._errors) >= 2 else 0.0
        return self.kp * error + self.ki * integral + self.kd * derivative

    def reset(self) -> None:
        self._errors.clear()


@dataclass(frozen=True)
class VehicleConfig:
    wheelbase: float = 2.9  # [m]
    # [rad] road-wheel angle at steer = 1: CARLA's default wheel (70 deg), which PlanT's turn PID
    # gains were tuned on; at 0.7 rad the same gains strayed twice as far in turns (p99 1.35
    # against 0.66 m at 3 m/s: python bench/route_tracking.py --max-steer 0.7 --max-steer 1.22)
    max_steer: float = math.radians(70.0)
    max_accel: float = 3.0  # [m/s^2] at throttle 1
    max_decel: float = 8.0  # [m/s^2] at brake 1
    drag: float = 0.05  # [1/s] deceleration proportional to speed
    max_speed: float = 30.0  # [m/s]

    def __post_init__(self) -> None:
        for name in ("wheelbase", "max_accel", "max_decel", "max_speed"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 < self.max_steer < math.pi / 2:
            raise ValueError(f"max_steer must be in (0, pi/2) [rad], got {self.max_steer}")
        if self.drag < 0:
            raise ValueError(f"drag must be >= 0, got {self.drag}")


LATERAL = ("pid", "pursuit")  # ControllerConfig.lateral


@dataclass(frozen=True)
class ControllerConfig:
    """Constants of the PlanT / CarFormer agent's controller and creeping logic."""

    speed_kp: float = 5.0
    speed_ki: float = 0.5
    speed_kd: float = 1.0
    speed_window: int = 20
    turn_kp: float = 0.9
    turn_ki: float = 0.75
    turn_kd: float = 0.3
    turn_window: int = 20
    waypoint_dt: float = 0.5  # [s] between consecutive predicted waypoints
    brake_speed: float = 0.4  # [m/s] desired speed below which we brake
    brake_ratio: float = 1.1  # brake when speed / desired exceeds this
    clip_delta: float = 0.25  # [m/s] cap on the speed error fed to the speed PID
    max_throttle: float = 0.75
    brake_steer_damping: float = 0.5  # steer is scaled by this while braking
    # Below this speed the heading error is zeroed so it doesn't pile up in the
    # turn PID's integral while the car cannot turn anyway (TransFuser does the same).
    steer_min_speed: float = 0.01  # [m/s]
    stand_speed: float = 0.1  # [m/s] below this the car counts as standing
    creep_after: float = 12.5  # [s] of standing before a forced crawl
    creep_speed: float = 4.0  # [m/s] speed implied by the crawl waypoints
    creep_duration: float = 0.5  # [s] how long a forced crawl lasts
    # How the aim point becomes a steer: "pid" is PlanT's turn PID on the aim angle, whose gains
    # were tuned on CARLA's vehicle physics; "pursuit" is pure pursuit, the steer whose circle
    # through the centre of a kinematic bicycle passes the aim point, which follows a curving
    # path without the PID's lag (python bench/route_tracking.py --lateral pid --lateral pursuit).
    lateral: str = "pid"
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)  # the vehicle pure pursuit steers
    # pure pursuit aims this far along the waypoint path: lookahead_time x speed, at least
    # lookahead_min; PlanT's aim (the midpoint of wp0 and wp1) is 0.75 s ahead, which cuts a
    # junction turn by metres at 10 m/s
    lookahead_time: float = 0.3  # [s]
    lookahead_min: float = 2.0  # [m]

    def __post_init__(self) -> None:
        for name in ("speed_kp", "speed_ki", "speed_kd", "turn_kp", "turn_ki", "turn_kd",
                     "brake_speed", "steer_min_speed", "stand_speed"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("speed_window", "turn_window"):
            if getattr(self, name) < 2:
                raise ValueError(f"{name} must be >= 2 (the derivative needs two errors)")
        for name in ("waypoint_dt", "clip_delta", "creep_after", "creep_speed", "creep_duration"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.brake_ratio < 1.0:
            raise ValueError(f"brake_ratio must be >= 1, got {self.brake_ratio}")
        if not 0.0 < self.max_throttle <= 1.0:
            raise ValueError(f"max_throttle must be in (0, 1], got {self.max_throttle}")
        if not 0.0 <= self.brake_steer_damping <= 1.0:
            raise ValueError(f"brake_steer_damping must be in [0, 1], got {self.brake_steer_damping}")
        if self.lateral not in LATERAL:
            raise ValueError(f"lateral must be one of {', '.join(LATERAL)}, got {self.lateral!r}")


@dataclass
class Control:
    """One actuation command; steer positive = left (bevkit's y-left ego frame)."""

    steer: float  # [-1, 1], 1 = full left
    throttle: float  # [0, 1]
    brake: float  # [0, 1]

    def __post_init__(self) -> None:
        if not -1.0 <= self.steer <= 1.0:
            raise ValueError(f"steer must be in [-1, 1], got {self.steer}")
        if not 0.0 <= self.throttle <= 1.0:
            raise ValueError(f"throttle must be in [0, 1], got {self.throttle}")
        if not 0.0 <= self.brake <= 1.0:
            raise ValueError(f"brake must be in [0, 1], got {self.brake}")


def desired_speed(waypoints: np.ndarray, waypoint_dt: float = 0.5) -> np.ndarray:
    """The speed the controller aims for: waypoints (..., W >= 2, 2) -> (...) [m/s], from the
    gap between the first two waypoints (PlanT ignores the gap from the car to wp0, which
    mixes in the current speed)."""
    wp = np.asarray(waypoints, dtype=np.float64)
    return np.linalg.norm(wp[..., 1, :] - wp[..., 0, :], axis=-1) / waypoint_dt


def brakes(waypoints: np.ndarray, speed: np.ndarray | float, config: ControllerConfig | None = None) -> np.ndarray:
    """Whether the controller brakes for these waypoints (..., W >= 2, 2) at this speed (...)
    [m/s]: the desired speed is below `brake_speed` or the car is `brake_ratio` times faster."""
    c = config or ControllerConfig()
    desired = desired_speed(waypoints, c.waypoint_dt)
    return (desired < c.brake_speed) | (np.asarray(speed) > c.brake_ratio * desired)


class WaypointController:
    """PlanT-style controller: predicted ego-frame waypoints + speed -> Control."""

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self.config = config or ControllerConfig()
        c = self.config
        self.speed_pid = PIDController(c.speed_kp, c.speed_ki, c.speed_kd, c.speed_window)
        self.turn_pid = PIDController(c.turn_kp, c.turn_ki, c.turn_kd, c.turn_window)

    def control(self, waypoints: np.ndarray, speed: float) -> Control:
        """waypoints: (W >= 2, 2) ego frame [m], waypoint_dt apart, the first one
        waypoint_dt ahead of now; speed: current speed [m/s]."""
        wp = np.asarray(waypoints, dtype=np.float64)
        if wp.ndim != 2 or wp.shape[1] != 2 or len(wp) < 2:
            raise ValueError(f"waypoints must be (W >= 2, 2), got {wp.shape}")
        c = self.config

        desired = float(desired_speed(wp, c.waypoint_dt))  # [m/s]
        brake = bool(brakes(wp, speed, c))

        # Only positive speed errors drive the PID: slowing down is left to drag and
        # the brake rule above, and the cap keeps the throttle response gentle.
        delta = float(np.clip(desired - speed, 0.0, c.clip_delta))  # [m/s]
        throttle = float(np.clip(self.speed_pid.step(delta), 0.0, c.max_throttle))
        if brake:
            throttle = 0.0

        # y is left here, so a target on the left (positive angle) gives positive steer.
        if c.lateral == "pursuit":
            aim = along_path(wp, max(c.lookahead_time * speed, c.lookahead_min))
            steer = 0.0 if speed < c.steer_min_speed else pursuit_steer(aim, c.vehicle.wheelbase, c.vehicle.max_steer)
        else:  # PlanT: heading error towards the midpoint of wp0 and wp1, in units of 90 degrees
            aim = 0.5 * (wp[0] + wp[1])
            angle = math.degrees(math.atan2(aim[1], aim[0])) / 90.0
            if speed < c.steer_min_speed:
                angle = 0.0
            steer = float(np.clip(self.turn_pid.step(angle), -1.0, 1.0))
        if brake:
            steer *= c.brake_steer_damping

        return Control(steer=steer, throttle=throttle, brake=1.0 if brake else 0.0)

    def reset(self) -> None:
        self.speed_pid.reset()
        self.turn_pid.reset()


def along_path(waypoints: np.ndarray, distance: float) -> np.ndarray:
    """The point `distance` [m] along the path from the ego (the origin) through `waypoints`
    (W, 2) [m, ego frame]; past the end, the line through the last two points extended."""
    path = np.concatenate([np.zeros((1, 2)), waypoints])
    seg = np.diff(path, axis=0)
    length = np.linalg.norm(seg, axis=1)
    keep = length > 1e-6
    if not keep.any():
        return np.asarray(waypoints[-1], dtype=np.float64)
    seg, length = seg[keep], length[keep]
    start = np.concatenate([[0.0], np.cumsum(length)[:-1]])
    k = min(int(np.searchsorted(start, distance, side="right")) - 1, len(seg) - 1)
    origin = path[:-1][keep][k]
    return origin + seg[k] / length[k] * (distance - start[k])


def pursuit_steer(aim: np.ndarray, wheelbase: float, max_steer: float) -> float:
    """Pure pursuit for `KinematicBicycle` (reference point halfway between the axles): the
    steer in [-1, 1] whose path from the ego's centre curves through `aim` (ego frame [m]).
    The centre moves at the slip angle b off the heading (tan b = tan(delta) / 2) on a circle
    of curvature 2 sin(b) / wheelbase; the circle leaving in that direction through a point at
    distance d and angle a has curvature 2 sin(a - b) / d. Equal: tan b = L sin a / (d + L cos a)."""
    d = math.hypot(aim[0], aim[1])
    if d < 1e-3:
        return 0.0
    a = math.atan2(aim[1], aim[0])
    beta = math.atan2(wheelbase * math.sin(a), d + wheelbase * math.cos(a))
    delta = math.atan(2.0 * math.tan(beta)) if abs(beta) < math.pi / 2 - 1e-6 else math.copysign(math.pi / 2, beta)
    return float(np.clip(delta / max_steer, -1.0, 1.0))


def crawl_waypoints(creep_speed: float, waypoint_dt: float = 0.5, n: int = 4) -> np.ndarray:
    """(n, 2) straight-ahead ego-frame waypoints that imply `creep_speed` [m/s]."""
    if creep_speed < 0 or waypoint_dt <= 0 or n < 2:
        raise ValueError("need creep_speed >= 0, waypoint_dt > 0 and n >= 2")
    x = creep_speed * waypoint_dt * np.arange(1, n + 1)  # [m]
    return np.stack([x, np.zeros(n)], axis=-1)


class Creeper:
    """Forces a short crawl after the ego has stood still too long without a reason.

    Learned planners sometimes freeze (e.g. behind a car that has since left). Standing
    only counts while there is no red light and nothing occupies the space ahead; either
    of those resets the timer and aborts a crawl in progress, since then standing is right.
    """

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self.config = config or ControllerConfig()
        self.standing_time = 0.0  # [s]
        self.crawl_left = 0.0  # [s] of forced crawl still to go

    def update(self, dt: float, speed: float, red_light: bool, blocked_ahead: bool) -> bool:
        """Advance by dt [s]; True if the agent should drive crawl_waypoints() this step."""
        c = self.config
        if red_light or blocked_ahead:
            self.standing_time = 0.0
            self.crawl_left = 0.0
            return False
        if self.crawl_left <= _EPS:
            self.standing_time = self.standing_time + dt if speed < c.stand_speed else 0.0
            if self.standing_time >= c.creep_after - _EPS:
                self.crawl_left = c.creep_duration
                self.standing_time = 0.0  # the standing timer restarts after the crawl
        if self.crawl_left > _EPS:
            self.crawl_left -= dt
            return True
        return False

    def crawl_waypoints(self) -> np.ndarray:
        return crawl_waypoints(self.config.creep_speed, self.config.waypoint_dt)

    def reset(self) -> None:
        self.standing_time = 0.0
        self.crawl_left = 0.0


class KinematicBicycle:
    """Kinematic bicycle model of the bounding-box centre (front steer, centre halfway
    between the axles), forward only."""

    def __init__(self, config: VehicleConfig | None = None) -> None:
        self.config = config or VehicleConfig()

    def step(self, x: float, y: float, yaw: float, speed: float, control: Control,
             dt: float) -> tuple[float, float, float, float]:
        """One explicit-Euler step of dt [s]; world pose [m, m, rad] and speed [m/s]."""
        c = self.config
        delta = float(np.clip(control.steer, -1.0, 1.0)) * c.max_steer  # [rad]
        # Slip angle of the velocity at the centre, which sits wheelbase/2 from each axle.
        beta = math.atan(0.5 * math.tan(delta))
        x += speed * math.cos(yaw + beta) * dt
        y += speed * math.sin(yaw + beta) * dt
        yaw = float(wrap_angle(yaw + speed / (0.5 * c.wheelbase) * math.sin(beta) * dt))
        accel = control.throttle * c.max_accel - control.brake * c.max_decel - c.drag * speed
        speed = float(np.clip(speed + accel * dt, 0.0, c.max_speed))  # no reversing
        return x, y, yaw, speed


def waypoints_from_trajectory(xy_future_world: np.ndarray, ego_x: float, ego_y: float,
                              ego_yaw: float) -> np.ndarray:
    """Future world positions (W, 2) [m] -> ego-frame waypoints (W, 2) for the controller."""
    xy = np.asarray(xy_future_world, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"trajectory must be (W, 2), got {xy.shape}")
    return to_ego_frame(xy, ego_x, ego_y, ego_yaw)
