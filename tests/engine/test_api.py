"""The curated public API (umm_engine/__init__.py): every name resolves, lazily, and the docstring's example runs."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np

import umm_engine


def test_every_public_name_resolves_to_what_its_module_defines() -> None:
    import importlib

    for name in umm_engine.__all__:
        module, attr = umm_engine._API[name]
        assert getattr(umm_engine, name) is getattr(importlib.import_module(module), attr), name
    assert set(umm_engine.__all__) <= set(dir(umm_engine))


def test_an_unknown_name_is_an_attribute_error_naming_it() -> None:
    try:
        umm_engine.no_such_thing  # noqa: B018
    except AttributeError as e:
        assert "no_such_thing" in str(e)
    else:
        raise AssertionError("no AttributeError")


def test_importing_the_package_loads_no_layer() -> None:
    """`import umm_engine` is cheap: numba and the layers load only when a name is used."""
    code = "import sys, umm_engine; print(sorted(m for m in sys.modules if m.startswith(('umm_engine.', 'numba'))))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_the_docstring_example_runs_and_the_slider_reaches_its_target() -> None:
    example = textwrap.dedent(umm_engine.__doc__.split("::", 1)[1].split("Names load", 1)[0])
    scope: dict[str, object] = {}
    exec(compile(example, "umm_engine example", "exec"), scope)
    run = scope["run"]
    p_s = run.x[:, 10]
    assert abs(scope["eq"].x_r[10] - 0.1) < 1e-12
    assert np.isfinite(p_s).all() and abs(p_s[-1] - 0.2) < 2e-3
