"""The expert's fork in a second SUMO process, so the episode's own simulation is never reloaded.

`SumoBackend.expert_waypoints` (DAgger's oracle, the `expert-waypoints` policy) asks what
SUMO's expert would do from the current state. Saving the state and loading it back into the
episode's own simulation after the look-ahead corrupted it (SUMO 1.28):
with a fork every 5 steps the traffic drifts from
the same episode without forks (after 240 steps 8 vehicles are in one run only and one is 222
m away), and in a debugging run on `sumo-smoke` a truck inside a junction froze from the first
reload on, the expert of the later forks waited behind it and the episode timed out. Repeated
`loadState` calls into one process do not reset it fully either: one state loaded three times,
each followed by the same 20 steps, puts a vehicle at three places. So the fork runs in a
separate `sumo` process over TraCI and restarts its simulation from the saved state for every
look-ahead (`load` with `--load-state`: the same place every time), at 129 ms per 20-step
look-ahead against 77 ms for the in-process reload. Whatever happens in the fork does not
reach the episode.

One fork process per backend (per episode process), started on first use and closed with
the backend.
"""
from __future__ import annotations

import contextlib
import io
import itertools
import math
import os
import subprocess

import numpy as np

from bevkit.backends.sumo.tools import sumo_tool

_LABELS = itertools.count()


class ExpertFork:
    """A second simulation of the same network that replays saved states for look-aheads."""

    def __init__(self, sumo_args: list[str]):
        from traci import main as traci  # the socket client: `import traci` is libsumo here (LIBSUMO_AS_TRACI)

        self.label = f"bevkit-fork-{os.getpid()}-{next(_LABELS)}"
        # the episode's own arguments (network, traffic, collision rules) without its first
        # element, the program name libsumo ignores
        self.args = list(sumo_args[1:])
        # traci prints "Retrying" while the server starts up; sumo's own output is not ours either
        with contextlib.redirect_stdout(io.StringIO()):
            traci.start([sumo_tool("sumo"), *self.args], label=self.label, stdout=subprocess.DEVNULL, doSwitch=False)
        self.conn = traci.getConnection(self.label)
        # what the socket client raises (not libsumo's TraCIException, which `traci` names here)
        self.error = traci.connection.TraCIException

    def look_ahead(self, state_file: str, ego: str, steps: int, every: int, ego_setup,
                   ego_length: float) -> np.ndarray:
        """Load `state_file`, let SUMO's expert drive `ego` (`ego_setup(connection)` hands it
        over, and answers how many simulation steps it took itself), and step on to `steps` x
        `every` steps: the ego's box centres [m, world] after every `every` steps, fewer rows
        where it arrives. TraCI speed caps are not part of a state file, so the background
        vehicles that yield to the external ego in the episode drive on their own here, as they
        should behind SUMO's own ego."""
        c = self.conn
        c.load([*self.args, "--load-state", state_file])
        taken = int(ego_setup(c) or 0)
        out = []
        for k in range(taken, steps * every):
            c.simulationStep()
            if (k + 1) % every:
                continue
            if ego in c.simulation.getArrivedIDList() or ego not in c.vehicle.getIDList():
                break
            (fx, fy), a = c.vehicle.getPosition(ego), math.radians(90.0 - c.vehicle.getAngle(ego))
            out.append((fx - 0.5 * ego_length * math.cos(a), fy - 0.5 * ego_length * math.sin(a)))
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:  # the process may be gone already (interpreter shutdown)
            pass
