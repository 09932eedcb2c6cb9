"""What `umm` loads: the entry point imports no numerics, `umm compare` none of the slow scipy packages, the
fitting machinery or plotting, and a second `umm compare` loads numba's cached kernels without compiling.

No wall-clock bound here (slow machines flake): benchmarks/bench_compare.py measures the time."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

SLOW = ["scipy.optimize", "scipy.signal", "scipy.stats", "scipy.interpolate", "control", "matplotlib", "sympy"]
OURS_NOT_NEEDED = ["umm_engine.lab.diagnose", "umm_engine.lab.fitting", "umm_engine.sim.simulate", "server"]


def _python(code: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env={**os.environ, **(env or {})}
    )


def _loaded(argv: list[str]) -> list[str]:
    code = (
        "import contextlib, io, json, sys\n"
        "from umm_cli.main import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        f"    rc = main({argv!r})\n"
        "print(json.dumps([rc, sorted(sys.modules)]))\n"
    )
    out = _python(code)
    assert out.returncode == 0, out.stderr
    rc, modules = json.loads(out.stdout.strip().splitlines()[-1])
    assert rc == 0
    return modules


def _synth(tmp_path: Path) -> Path:
    from umm_engine.lab.excitation import Excitation
    from umm_engine.lab.measurement import sidecar_path
    from umm_engine.lab.synth import sidecar, synthesize, to_csv

    meas, _ = synthesize([], Excitation(duration=4.0), seed=1)
    path = tmp_path / "rec.csv"
    path.write_text(to_csv(meas))
    sidecar_path(path).write_text(json.dumps(sidecar(meas)))
    return path


def test_the_entry_point_imports_no_numerics() -> None:
    out = _python("import json, sys, umm_cli.main; print(json.dumps(sorted(sys.modules)))")
    assert out.returncode == 0, out.stderr
    loaded = json.loads(out.stdout)
    assert not [m for m in loaded if m.split(".")[0] in ("numpy", "numba", "scipy", "control", "matplotlib")]


def test_compare_imports_neither_slow_scipy_nor_the_fitting(tmp_path: Path) -> None:
    modules = set(_loaded(["compare", str(_synth(tmp_path))]))
    assert "umm_engine.lab.replay" in modules and "numba" in modules  # it did replay
    assert not [m for m in SLOW + OURS_NOT_NEEDED if m in modules]


def test_a_second_compare_loads_the_cached_kernels_and_compiles_nothing(tmp_path: Path) -> None:
    path = _synth(tmp_path)
    code = f"from umm_cli.main import main; raise SystemExit(main(['compare', {str(path)!r}]))"
    runs = [_python(code, {"NUMBA_DEBUG_CACHE": "1"}) for _ in range(2)]
    assert all(r.returncode == 0 for r in runs), runs[-1].stderr
    second = runs[1].stdout + runs[1].stderr
    assert "[cache] data loaded" in second
    assert "[cache] data saved" not in second, [line for line in second.splitlines() if "saved" in line]
