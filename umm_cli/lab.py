"""`umm compare | diagnose | discover | fit | synth`: the model lab on the command line (`umm ledger`: lab_ledger)."""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from umm_cli.lab_fleet import fail as _fail


def _guarded(cmd: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """`cmd`, with a model that diverges on the data (values far outside what the rig can do, e.g. a term's
    coefficient) reported as a clear input error (exit 2), not a traceback."""

    @functools.wraps(cmd)
    def run(args: argparse.Namespace) -> int:
        try:
            return cmd(args)
        except FloatingPointError as exc:
            return _fail(f"{exc}: the model is unstable with the given values; give smaller ones (--effect, --term)")

    return run


def _progress(args: argparse.Namespace):
    if getattr(args, "json", False):
        return None
    start = time.perf_counter()
    return lambda text: print(f"  {time.perf_counter() - start:6.1f} s  {text}", file=sys.stderr, flush=True)


def _ledger(args: argparse.Namespace, data: Path):
    from umm_engine.lab.ledger import Ledger, default_ledger_path

    return Ledger(Path(args.ledger) if args.ledger else default_ledger_path(data))


def _model(args: argparse.Namespace, meas, data: Path, customs: tuple = ()):
    """The LabModel of --model VERSION (default: base) for this measurement, and the version id.

    customs: the user effects of --effects-module, which a version's effects may name (discovered effects
    are rebuilt from the terms the ledger keeps).
    """
    from umm_engine.lab.catalog import LabModel
    from umm_engine.lab.versions import record_effect

    version_id = args.model or "base"
    if version_id == "base" and not args.ledger:
        return LabModel.for_measurement(meas), "base"
    version = _ledger(args, data).get(version_id)
    try:
        effects = [record_effect(e, customs) for e in version.effects]
    except ValueError as exc:
        raise ValueError(f"model {version.id}: {exc}") from None
    return LabModel.for_measurement(meas, effects=effects), version.id


def _user_effects(args: argparse.Namespace) -> tuple:
    """The user effects (`CustomEffect`s at module level) of the --effects-module files, in file order.

    Each file is imported as its own module (nothing is registered anywhere); a name defined by two
    different effects is refused, naming both files.
    """
    import importlib.util

    from umm_engine.lab.catalog import CustomEffect

    found: dict[str, tuple[CustomEffect, str]] = {}
    paths = list(dict.fromkeys(getattr(args, "effects_module", None) or []))  # a file given twice: once
    for i, path in enumerate(paths):
        spec = importlib.util.spec_from_file_location(f"umm_user_effects_{i}", path)
        if spec is None or spec.loader is None or not Path(path).is_file():
            raise ValueError(f"--effects-module {path!r}: not a readable Python file")
        module = importlib.util.module_from_spec(spec)
        try:
            spec.loader.exec_module(module)
        except Exception as exc:  # the user's code: report it as an input error, not a traceback
            raise ValueError(f"--effects-module {path!r}: importing it failed: {type(exc).__name__}: {exc}") from None
        mine = [v for v in vars(module).values() if isinstance(v, CustomEffect)]
        if not mine:
            raise ValueError(
                f"--effects-module {path!r}: defines no effect (decorate a function with "
                "@custom_effect at module level)"
            )
        for eff in mine:
            seen = found.get(eff.name)
            if seen is not None and seen[0] is not eff:
                where = f"both in {path!r}" if seen[1] == path else f"in {seen[1]!r} and in {path!r}"
                raise ValueError(f"--effects-module: user effect {eff.name!r} is defined twice, {where}; rename one")
            found.setdefault(eff.name, (eff, path))
    return tuple(eff for eff, _ in found.values())


def _load(path: str):
    from umm_engine.lab.measurement import load_measurement

    try:
        return load_measurement(path)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the measurement file ({exc.strerror or exc})") from None


def _inputs(args: argparse.Namespace) -> tuple:
    """What every lab command starts from: the user effects, the measurement, its --model and the version id.

    ValueError (the caller prints it) for an unreadable file, a bad --effects-module or an unknown version.
    """
    from umm_cli import lab_fleet

    lab_fleet.resolve_run(args)  # --run ID --data-dir DIR: the recorded run's CSV (a no-op for a data file)
    customs = _user_effects(args)
    meas = lab_fleet.load_input(args) if getattr(args, "run", None) else _load(args.data)
    model, vid = _model(args, meas, Path(args.data), customs)
    return customs, meas, model, vid


def cmd_compare(args: argparse.Namespace) -> int:
    from umm_engine.lab.compare import measurement_report  # not via diagnose: that imports scipy.optimize
    from umm_engine.lab.replay import replay

    try:
        _, meas, model, vid = _inputs(args)
        rep = replay(meas, model, horizon=args.horizon)
    except ValueError as exc:
        return _fail(str(exc))
    report = measurement_report(meas, rep.outputs)
    if args.plot:
        from umm_cli.lab_plots import plot_compare

        plot_compare(
            meas.t,
            {c: meas.columns[c] for c in meas.output_channels},
            rep.outputs,
            report,
            args.plot,
            title=f"{Path(args.data).name}: model {vid}" + (f", {args.horizon}-step" if args.horizon else ""),
        )
    if args.json:
        print(json.dumps({"data": args.data, "model": vid, "horizon": args.horizon, **report.as_dict()}, indent=2))
    else:
        print(f"{args.data}: model {vid}, {'free run' if not args.horizon else f'{args.horizon}-step prediction'}")
        print(report.summary())
        if args.plot:
            print(f"plot: {args.plot}")
    return 0


def cmd_diagnose(args: argparse.Namespace) -> int:
    from umm_engine.lab.diagnose import diagnose

    try:
        _, meas, model, vid = _inputs(args)
    except ValueError as exc:
        return _fail(str(exc))
    try:
        with ThreadPoolExecutor(max_workers=args.workers) as pool:
            result = diagnose(meas, model, candidates=args.candidate, progress=_progress(args), map_fn=pool.map)
    except ValueError as exc:
        return _fail(f"--candidate: {exc}")
    doc = {"data": args.data, "model": vid, **result.as_dict()}
    if args.plot:
        from umm_cli.lab_plots import plot_diagnosis

        plot_diagnosis(
            [c.as_dict() for c in result.candidates],
            args.plot,
            title=f"{Path(args.data).name}: what each effect explains (model {vid})",
            baseline_nrmse=result.baseline_nrmse,
        )
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    print(
        f"{args.data}: model {vid}, baseline NRMSE {result.baseline_nrmse:.4f} "
        f"(fit {', '.join(f'{c} {v:.2f} %' for c, v in result.baseline_fit_percent.items())})"
    )
    for c in result.candidates:
        mark = "*" if c.significant else " "
        how = "fitted  " if c.fitted else "screened"
        print(
            f" {mark} {c.effect:26s} {how} held-out {c.improvement_percent:+7.2f} % "
            f"(explains {c.explained_percent:5.1f} %)  {c.params}"
        )
    print(f"verdict: {result.message}")
    if result.partial:
        print(f"partial: {result.partial['effect']} explains {result.partial['explained_percent']:.1f} % of the error")
    if result.unexplained:
        u = result.unexplained
        print(f"unexplained: {u['channel']} at {u['frequency_hz']:.2f} Hz ({u['source']})")
    if result.candidates and result.candidates[0].significant:
        print(f"evidence: {result.candidates[0].explanation}")
    if result.cost:
        print(f"cost: {result.cost['replays']} replays, {result.cost['sensitivity_passes']} sensitivity passes")
    if args.plot:
        print(f"plot: {args.plot}")
    return 0


def cmd_discover(args: argparse.Namespace) -> int:
    """`umm discover`: terms outside the catalog (or a refusal naming channel and frequency); exit 0 either way."""
    from umm_engine.lab.discover import discover

    try:
        _, meas, model, vid = _inputs(args)
    except ValueError as exc:
        return _fail(str(exc))
    result = discover(meas, model, progress=_progress(args))
    if args.plot:
        from umm_cli.lab_plots import plot_discovery

        plot_discovery(result, args.plot, title=f"{Path(args.data).name}: discovery (model {vid})")
    if args.json:
        print(json.dumps({"data": args.data, "model": vid, **result.as_dict()}, indent=2))
        return 0
    print(f"{args.data}: model {vid}, mean NRMSE {result.nrmse_before:.4f} -> {result.nrmse_after:.4f}")
    for t in result.terms:
        print(f"  term  {t.row}: {t.coefficient:+.5g} * {t.expression}   [{t.units}]")
    print(f"verdict: {result.message}")
    if args.plot:
        print(f"plot: {args.plot}")
    return 0


def _fit_targets(args: argparse.Namespace, meas, model) -> tuple[list, str]:
    """What `umm fit` adds: the --effect names, plus the --term / --discovered terms as one new effect; and a note."""
    from umm_engine.lab.versions import check_visible, parse_terms, term_effect_for

    targets: list = list(args.effect or [])
    terms = parse_terms(args.term) if args.term else []
    check_visible(terms, meas.slider_mode)
    note = [f"--effect {e}" for e in targets] + [f"--term '{t.row}: {t.expression}'" for t in terms]
    if args.discovered:
        from umm_engine.lab.discover import discover

        found = discover(meas, model, progress=_progress(args))
        if not found.terms:
            raise ValueError(f"--discovered: discovery proposes no term ({found.message})")
        terms += list(found.terms)
        note.append("--discovered (" + ", ".join(f"{t.row}: {t.expression}" for t in found.terms) + ")")
    if terms:
        targets.append(term_effect_for(terms, [e.name for e in model.effects] + targets))
    if not targets:
        raise ValueError("give what to fit: --effect NAME, --term 'ROW: EXPRESSION' or --discovered")
    return targets, "umm fit " + " ".join(note)


def cmd_fit(args: argparse.Namespace) -> int:
    from umm_cli.lab_fleet import fit_robot
    from umm_engine.lab.fitting import fit_effects
    from umm_engine.lab.replay import replay
    from umm_engine.lab.versions import record_dict

    try:
        customs, meas, model, vid = _inputs(args)
        data = Path(args.data)
        ledger = _ledger(args, data)
        robot = fit_robot(args, meas)
        targets, notes = _fit_targets(args, meas, model)
        result = fit_effects(meas, model, targets, progress=_progress(args), customs=customs)
    except ValueError as exc:
        return _fail(str(exc))
    from umm_engine.lab.compare import measurement_report

    records = [record_dict(e, result.uncertainty.get(e.name, {})) for e in result.model.effects]
    params = {r["name"]: r["params"] for r in records}
    unc = {r["name"]: r["uncertainty"] for r in records}
    report = measurement_report(meas, replay(meas, result.model).outputs)
    notes += f" (run {args.run} of {args.data_dir})" if getattr(args, "run", None) else ""
    version = ledger.add_version(vid, records, evaluations={data: report}, notes=notes, robot=robot)
    before = measurement_report(meas, replay(meas, model).outputs)
    ledger.evaluate(vid, data, before)
    doc = {
        "version": version.id,
        "parent": vid,
        "robot": version.robot,
        "effects": [e.name for e in result.model.effects],
        "params": params,
        "uncertainty": unc,
        "terms": {r["name"]: r["terms"] for r in records if "terms" in r},
        "nrmse_before": before.mean_nrmse,
        "nrmse_after": report.mean_nrmse,
        "fit_percent": report.fit_percent,
        "ledger": str(ledger.path),
    }
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        print(
            f"{version.id} (from {vid}{f', robot {robot}' if robot else ''}) in {ledger.path}: "
            f"NRMSE {before.mean_nrmse:.4f} -> {report.mean_nrmse:.4f}"
        )
        for r in records:
            terms = r.get("terms", [])
            for i, (p, v) in enumerate(r["params"].items()):
                what = f"  ({terms[i]['row']}: {p}*{terms[i]['expression']})" if terms else ""
                print(f"  {r['name']}.{p} = {v:.6g} +- {unc[r['name']].get(p, float('nan')):.2g}{what}")
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    from umm_engine.lab.excitation import Excitation
    from umm_engine.lab.synth import parse_effect, sidecar, synthesize, to_csv

    try:
        customs = _user_effects(args)
        effects = [parse_effect(text, customs) for text in args.effect]
        if args.term:
            from umm_engine.lab.versions import check_visible, parse_terms, term_effect_for

            terms = parse_terms(args.term)
            check_visible(terms, args.slider)
            if any(t.coefficient == 0.0 for t in terms):
                raise ValueError("--term: a hidden term needs its coefficient, e.g. 'p_mz: -4.0*dp_s'")
            effects.append(term_effect_for(terms, [e.name for e in effects]))
        meas, _ = synthesize(effects, Excitation(duration=args.duration), seed=args.seed, slider_mode=args.slider)
    except ValueError as exc:
        return _fail(str(exc))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(to_csv(meas))
    out.with_suffix(".meta.json").write_text(json.dumps(sidecar(meas), indent=2))
    if args.json:
        print(json.dumps({"out": str(out), "samples": meas.n, "duration": args.duration, "seed": args.seed}))
    else:
        print(f"wrote {out} ({meas.n} samples) and {out.with_suffix('.meta.json').name}")
    return 0


def add_parsers(sub) -> None:
    from umm_cli.lab_fleet import add_run_arguments
    from umm_cli.lab_ledger import add_ledger_parser

    def common(p, model: bool = True, run: bool = False) -> None:
        if run:  # or --run ID --data-dir DIR: a run a service recorded
            p.add_argument("data", nargs="?", help="measurement CSV (a .meta.json sidecar beside it is read)")
            add_run_arguments(p)
        else:
            p.add_argument("data", help="measurement CSV (a .meta.json sidecar beside it is read)")
        if model:
            p.add_argument("--model", help="ledger version to start from (default: base, the Table 1 model)")
        p.add_argument("--ledger", help="ledger file (default: umm-ledger.sqlite beside the data)")
        p.add_argument("--json", action="store_true", help="print one JSON object")
        p.add_argument(
            "--effects-module",
            action="append",
            metavar="FILE.py",
            help="Python file defining your own effects with @custom_effect (repeatable)",
        )

    p = sub.add_parser(
        "compare",
        help="how far the model is from a measurement, and where",
        description="Replay the measured inputs through the model; fit %, residual analysis.",
    )
    common(p)
    p.add_argument("--horizon", type=int, help="K-step-ahead prediction instead of a free run")
    p.add_argument("--plot", help="PNG: measured vs model, residuals, residual spectrum")
    p.set_defaults(func=_guarded(cmd_compare))

    p = sub.add_parser(
        "diagnose",
        help="which physical effect is missing",
        description="Fit every catalog effect, rank them on held-out data, give a verdict. The data: a measurement "
        "CSV, or a run a service recorded (--run ID --data-dir DIR [--robot R]).",
    )
    common(p, run=True)
    p.add_argument("--plot", help="PNG: what each candidate explains")
    p.add_argument("--workers", type=int, default=2, help="candidates fitted in parallel (default 2)")
    p.add_argument("--candidate", action="append", help="catalog effect to try (repeatable; default: all of them)")
    p.set_defaults(func=_guarded(cmd_diagnose))

    p = sub.add_parser(
        "discover",
        help="find terms outside the catalog (or say why none fits)",
        description="Sparse regression of the residual generalised force on readable functions of state "
        "and inputs; terms accepted only when they lower the held-out output error clearly.",
    )
    common(p)
    p.add_argument("--plot", help="PNG: residual force per row with the terms' part, output error before/after")
    p.set_defaults(func=_guarded(cmd_discover))

    p = sub.add_parser(
        "fit",
        help="fit effects and record a new model version in the ledger",
        description="Fit the named effects (catalog, user, or discovered terms) on top of --model and record the "
        "result in the ledger (with the robot the data came from: --robot, or the dataset's own). The data: a "
        "measurement CSV, or a run a service recorded (--run ID --data-dir DIR [--robot R]; ledger: DIR's).",
    )
    common(p, run=True)
    p.add_argument(
        "--effect",
        action="append",
        help="catalog effect name, or a user effect of --effects-module (repeatable)",
    )
    p.add_argument(
        "--term",
        action="append",
        metavar="'ROW: EXPRESSION'",
        help="a term outside the catalog, a generalised force coefficient*EXPRESSION on the ROW equation, e.g. "
        "'p_mz: dp_s' or 'theta_p1: abs(dtheta_p1)*dtheta_p1' (repeatable; coefficients fitted by output error)",
    )
    p.add_argument(
        "--discovered",
        action="store_true",
        help="run `umm discover` first and fit the terms it proposes",
    )
    p.set_defaults(func=_guarded(cmd_fit))

    add_ledger_parser(sub)

    p = sub.add_parser(
        "synth",
        help="write a measurement file from the simulator with hidden effects",
        description="Simulate a validation experiment (impulses, multisine, slider moves) with "
        "hidden effects, sensor noise and encoder quantisation.",
    )
    p.add_argument("--effect", action="append", default=[], help="NAME:param=value,... (repeatable)")
    p.add_argument(
        "--term",
        action="append",
        metavar="'ROW: COEF*EXPRESSION'",
        help="hidden physics outside the catalog, a generalised force on the ROW equation, e.g. 'p_mz: -4.0*dp_s' "
        "(repeatable)",
    )
    p.add_argument("--seed", type=int, default=0, help="excitation and noise seed")
    p.add_argument("--duration", type=float, default=30.0, help="seconds (default 30)")
    p.add_argument(
        "--slider",
        default="kinematic",
        choices=("kinematic", "force"),
        help="kinematic: p_s imposed, as the rig's stepper (default); force: f_s recorded as the input",
    )
    p.add_argument("--out", required=True, help="CSV path (the sidecar goes beside it)")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.add_argument(
        "--effects-module",
        action="append",
        metavar="FILE.py",
        help="Python file defining your own effects with @custom_effect (repeatable)",
    )
    p.set_defaults(func=_guarded(cmd_synth))
