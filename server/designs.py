"""Controller designs for a running service, built in a worker process so the engine loop keeps its deadlines.

Why a process: a schedule is 49 designs (Riccati solutions, QP condensing, eigenvalues), ~0.1 s of numpy and
LAPACK calls that hold the GIL for milliseconds at a time; built in the server's process while the loop runs
it made the loop miss 3-6 % of its ticks during a retune. The worker keeps the model and the operating points
of each policy between calls, so a retune costs only the designs; the schedule comes back pickled (~0.25 MB,
~1.5 ms to load; an mpc-c schedule with its condensed QPs ~9 MB, ~2.4 ms) and is judged in the server.
"""

from __future__ import annotations

from collections.abc import Callable

from server.worker import WorkerError, WorkerProcess
from umm_engine.control.mpc import MPCDesignError
from umm_engine.control.presets import Preset
from umm_engine.control.schedule import GainSchedule, OperatingPoints, build_schedule, operating_points
from umm_engine.control.shaping import ShaperSchedule, shaper_schedule
from umm_engine.live.constrained_check import check_constrained
from umm_engine.model.dynamics import Model
from umm_engine.model.equilibrium import EquilibriumError, Policy
from umm_engine.model.params import Params

#: A design should take ~0.1-0.5 s; beyond this the worker is judged stuck and restarted.
DESIGN_TIMEOUT_S = 60.0

_cache: dict[Params, tuple[Model, dict[Policy, OperatingPoints]]] = {}  # the worker process's own


def _build(args: dict, progress: Callable[[float | None, str], None]) -> tuple[GainSchedule, list[dict]]:
    """Worker side: the schedule of `args` (name, preset, policy, params) and, for a constrained one (mpc-c), the
    problems its closed-loop check finds (`check_constrained`: a move at four travel points, ~2-3 s).
    Ill-posed designs raise ValueError."""
    params: Params = args["params"]
    if params not in _cache:
        _cache.clear()
        _cache[params] = (Model(params), {})
    model, ops = _cache[params]
    policy = Policy(args["policy"])
    try:
        if policy not in ops:
            ops[policy] = operating_points(model, policy)
        schedule = build_schedule(args["name"], model, args["preset"], policy, ops=ops[policy])
    except (EquilibriumError, MPCDesignError) as exc:
        raise ValueError(str(exc)) from None
    checked = schedule.qp is not None and schedule.stable
    problems = check_constrained(schedule, model, slider=args.get("slider", "stepper")) if checked else []
    return schedule, problems


def _shaper(args: dict, progress: Callable[[float | None, str], None]) -> ShaperSchedule:
    """Worker side: the `kind` shaper over the travel (the dominant out-of-plane mode at 13 slider positions)."""
    params: Params = args["params"]
    if params not in _cache:
        _cache.clear()
        _cache[params] = (Model(params), {})
    return shaper_schedule(_cache[params][0], args["kind"], slider=args["slider"])


def _warm(args: dict, progress: Callable[[float | None, str], None]) -> bool:
    """Worker side: import and compile what `_build` needs before the first real call."""
    _build(args, progress)
    return True


class Designer:
    """Builds schedules in one worker process; `start()` warms it up, `build()` blocks the calling thread only."""

    def __init__(self, params: Params, slider: str = "stepper") -> None:
        self.params = params
        self.slider = slider  #: the rig's slider drive, for a constrained law's closed-loop check
        self._worker = WorkerProcess("umm-design", nice=0)

    def start(self, name: str, preset: Preset, policy: str) -> None:
        """Start the worker and build one schedule there (imports, numba cache, operating points)."""
        self._worker.call(_warm, self._args(name, preset, policy), DESIGN_TIMEOUT_S)

    def build(self, name: str, preset: Preset, policy: str) -> tuple[GainSchedule, list[dict]]:
        """The schedule and its constrained check's problems (mpc-c; else []); ValueError when ill-posed,
        RuntimeError when the worker failed."""
        try:
            return self._worker.call(_build, self._args(name, preset, policy), DESIGN_TIMEOUT_S)
        except WorkerError as exc:
            if exc.value_error:
                raise ValueError(str(exc)) from None
            raise RuntimeError(f"the design worker failed: {exc}") from None
        except TimeoutError as exc:
            raise RuntimeError(f"the design worker failed: {exc}") from None

    def shaper(self, kind: str, slider: str) -> ShaperSchedule:
        """The ZV/ZVD shaper schedule of the model (~0.3 s of eigenvalue work, kept off the loop's process)."""
        try:
            return self._worker.call(_shaper, {"kind": kind, "slider": slider, "params": self.params}, DESIGN_TIMEOUT_S)
        except (WorkerError, TimeoutError) as exc:
            raise RuntimeError(f"the design worker failed: {exc}") from None

    def close(self) -> None:
        self._worker.stop(polite=True)

    def _args(self, name: str, preset: Preset, policy: str) -> dict:
        return {"name": name, "preset": preset, "policy": policy, "params": self.params, "slider": self.slider}
