"""The `polishcell` command line."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from sim.surfaces import SurfaceSpec


def _surface_arg(text: str) -> str | SurfaceSpec:
    """A preset name, or a JSON file with a user-defined surface (SurfaceSpec fields)."""
    if text.endswith(".json"):
        return SurfaceSpec.model_validate_json(Path(text).read_text())
    return text


def _fault_arg(text: str) -> Any:
    """A simulated fault as JSON (sim/faults.py's models): '{"fault": "yank", "after_s": 2}'."""
    from pydantic import TypeAdapter, ValidationError

    from sim.faults import InjectableFault

    try:
        return TypeAdapter(InjectableFault).validate_json(text)
    except ValidationError as exc:
        errors = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'fault'}: {e['msg']}" for e in exc.errors()
        )
        raise argparse.ArgumentTypeError(f"not a fault: {errors}") from None


def _inject_fault(session: Any, fault: Any) -> None:
    """Queue the fault for the demonstration's first tick (its after_s counts from there)."""
    from sim.commands import SimInjectFault, SimTickError
    from sim.faults import ControlError

    cmd = SimTickError(after_s=fault.after_s) if isinstance(fault, ControlError) else None
    session.loop.submit(cmd or SimInjectFault(fault))


def _cmd_demo(args: argparse.Namespace) -> int:
    from app.assembly import assemble
    from app.usecases.headless import run_demonstration
    from app.usecases.runfile import RunFileError, write_run
    from sim.surfaces import UnknownSurfaceError

    out = Path(args.out)
    if out.suffix.lower() not in (".parquet", ".csv"):
        print(f"error: --out must end in .parquet or .csv, got {out.name!r}", file=sys.stderr)
        return 2
    try:
        surface = _surface_arg(args.surface)
        session = assemble(surface, seed=args.seed, control_hz=args.control_hz)
    except UnknownSurfaceError as exc:
        print(f"error: {exc.args[0]}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:
        print(f"error: cannot use surface file {args.surface!r}: {exc}", file=sys.stderr)
        return 2
    name = session.config.surface.name
    bar = tqdm(total=args.cycles, unit="cycle", desc=f"{args.operator} on {name}", leave=True)

    last = [0.0]

    def progress(cycles: float) -> None:
        now = time.monotonic()
        if now - last[0] >= 0.25:  # redraw a few times a second, not every tick
            last[0] = now
            bar.n = round(min(cycles, float(args.cycles)), 2)
            bar.refresh()

    if args.fault is not None:
        _inject_fault(session, args.fault)
    try:
        rows, meta = run_demonstration(session, args.operator, args.cycles, args.seed, progress)
    except TimeoutError as exc:  # a fault that keeps the operator from finishing, and no trip
        bar.close()
        print(f"error: the demonstration did not finish: {exc}", file=sys.stderr)
        return 1
    trip = session.loop.controller.safety.tripped
    if args.fault is not None:
        meta["fault"] = args.fault.model_dump(mode="json")
        meta["safety_events"] = [
            {"t_s": e.t_s, "reason": e.reason.value, "detail": e.detail, "warning": e.warning}
            for e in session.loop.controller.safety.events
        ]
    if trip is None:
        bar.n = args.cycles
    bar.close()
    try:
        write_run(out, rows, meta)
    except RunFileError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if trip is not None:
        print(f"the cell faulted at {trip.t_s:.3f} s: {trip.reason.value}: {trip.detail}")
    print(
        f"wrote {len(rows)} ticks ({meta['sim_duration_s']:.1f} s at {meta['control_hz']:g} Hz) to "
        f"{out}; ink removed {meta['ink_removed'] * 100:.1f} %; "
        f"{meta['sim_duration_s'] / max(meta['wall_s'], 1e-9):.1f}× real time"
    )
    return 0


def _load_runs(paths: list[str]) -> tuple[list, list]:
    from app.usecases.runfile import read_run
    from models.learn import load_trials, run_id_of

    runs = []
    for p in paths:
        cols, meta = read_run(p)
        runs.append((run_id_of(p), cols, meta))
    return load_trials(runs)


def _epoch_bar(total_epochs: int, desc: str):
    bar = tqdm(total=total_epochs, unit="epoch", desc=desc)

    def progress(epoch: int, epochs: int, train: object, val: object) -> None:
        bar.n = epoch
        bar.refresh()

    return bar, progress


def _fit_from_runs(
    args: argparse.Namespace,
    suffix: str,
    min_runs: int,
    why: str,
    label: Callable[[int], str],
    fit: Callable[..., Any],
    write: Callable[[Path, Any], object],
) -> tuple[Any, int] | None:
    """What `train` and `cv` share: check the output name, load the runs, fit with an epoch bar,
    write the result. (result, number of runs), or None after printing the error."""
    from app.usecases.runfile import RunFileError
    from models.errors import ModelError
    from models.features import FeatureSet
    from models.train import TrainSettings

    out = Path(args.out)
    if out.suffix != suffix:
        print(f"error: --out must end in {suffix}, got {out.name!r}", file=sys.stderr)
        return None
    try:
        trials, metas = _load_runs(args.runs)
        if len(trials) < min_runs:
            raise ModelError(f"{why} needs at least {min_runs} runs, got {len(trials)}")
        settings = TrainSettings(epochs=args.epochs, seed=args.seed)
        bar, progress = _epoch_bar(settings.epochs, label(len(trials)))
        try:
            result = fit(trials, metas, FeatureSet(args.features), settings, progress)
        finally:
            bar.close()
        write(out, result)
    except (RunFileError, ModelError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None
    return result, len(trials)


def _cmd_train(args: argparse.Namespace) -> int:
    from models.artifact import save
    from models.learn import train_artifact

    done = _fit_from_runs(
        args,
        ".npz",
        2,
        "training (one run for validation)",
        lambda n: f"train {args.features}",
        train_artifact,
        lambda out, art: save(art, out),
    )
    if done is None:
        return 2
    art, n = done
    m = art.metrics
    print(
        f"wrote {args.out}: {args.features} features, trained on {n} runs "
        f"(validation {m['val_run']}, best epoch {m['best_epoch']}); validation RMSE x/y/z "
        f"{'/'.join(f'{v:.2f}' for v in m['val_rmse'])} N; alpha {art.alpha:.2f}, "
        f"beta {art.beta:.1f} N s/m"
    )
    return 0


def _write_json(out: Path, res: dict[str, Any]) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))


def _cmd_cv(args: argparse.Namespace) -> int:
    from models.cv import cross_validate

    done = _fit_from_runs(
        args,
        ".json",
        3,
        "leave-one-trial-out",
        lambda n: f"cv {args.features} ({n} folds)",
        lambda trials, metas, fs, st, progress: cross_validate(trials, fs, st, progress).as_dict(),
        _write_json,
    )
    if done is None:
        return 2
    res, _ = done
    for surface, row in res["per_surface"].items():
        cells = ", ".join(
            f"{name} {row[name]['z'][0]:.2f} ± {row[name]['z'][1]:.2f}" for name in row
        )
        print(f"{surface}: RMSE z {cells} N")
    print(f"wrote {args.out}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.seconds is None:
        args.seconds = 60.0 if args.what in ("dashboard", "soak") else 20.0
    if args.what == "sim":
        from bench.sim import run as bench_sim

        report = bench_sim(control_hz=args.control_hz, seconds=args.seconds, repeats=args.repeats)
        print(json.dumps(report, indent=2) if args.json else report["text"])
        return 0
    if args.what == "train":
        from bench.train import run as bench_train

        report = bench_train()
        print(json.dumps(report, indent=2) if args.json else report["text"])
        return 0
    if args.what == "server":
        from bench.server import run as bench_server

        report = bench_server(seconds=args.seconds, db_rps=args.db_rps, control_hz=args.control_hz)
        print(json.dumps(report, indent=2) if args.json else report["text"])
        return 0
    if args.what == "viewer":
        from bench.viewer import run as bench_viewer

        report = bench_viewer(seconds=args.seconds)
        print(json.dumps(report, indent=2) if args.json else report["text"])
        return 0
    if args.what == "dashboard":
        from bench.dashboard import run as bench_dashboard

        report = bench_dashboard(seconds=args.seconds, visit_3d=args.visit_3d)
        print(json.dumps(report, indent=2) if args.json else report["text"])
        return 0
    if args.what == "soak":
        from bench.soak import run as bench_soak

        report = bench_soak(seconds=args.seconds)
        print(json.dumps(report, indent=2) if args.json else report["text"])
        return 0
    if args.what == "inference":
        from bench.inference import run as bench_inference

        report = bench_inference()
        print(json.dumps(report, indent=2) if args.json else report["text"])
        return 0
    if args.what == "loop":
        from bench.loop import run as bench_loop

        if not 0 < args.minutes <= 60:
            print(
                f"error: --minutes must be above 0 and at most 60, got {args.minutes:g}",
                file=sys.stderr,
            )
            return 2
        if args.repo is not None and not (Path(args.repo) / "app" / "cli.py").is_file():
            print(f"error: {args.repo} is not a polishcell checkout", file=sys.stderr)
            return 2
        report = bench_loop(
            control_hz=args.control_hz, load=args.load, minutes=args.minutes, repo=args.repo
        )
        print(json.dumps(report, indent=2) if args.json else report["text"])
        return 0
    print(f"error: unknown benchmark {args.what!r}", file=sys.stderr)
    return 2


def _cmd_usecases(args: argparse.Namespace) -> int:
    from app.usecases.report import write_report
    from app.usecases.runner import UsecaseConfig, plan_steps

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"error: --out must be a directory, {out} is a file", file=sys.stderr)
        return 2
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        print(f"error: cannot write in {out}: {exc}", file=sys.stderr)
        return 2
    cfg = UsecaseConfig(quick=args.quick, seed=args.seed, control_hz=args.control_hz)
    bar = tqdm(total=plan_steps(cfg) + 1, unit="step", desc="use-cases")
    steps = 0

    def progress(step: str) -> None:
        nonlocal steps
        bar.set_postfix_str(step[:60])
        bar.n = steps
        bar.refresh()
        steps += 1

    try:
        report = write_report(out, cfg, progress)
    except OSError as exc:
        print(f"error: cannot write the report: {exc}", file=sys.stderr)
        return 2
    finally:
        bar.n = steps
        bar.close()
    failed = [c for c in report.checks if not c.passed]
    print(
        f"wrote {out / 'report.json'}, report.html, report.md and {len(report.figures)} "
        f"figures in {report.meta.duration_s:.0f} s; "
        f"{len(report.checks) - len(failed)} of {len(report.checks)} checks hold"
    )
    for c in failed:
        print(f"  does not hold: {c.name} ({c.detail})")
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    from app.assembly import BackendUnavailable, check_backend
    from app.main import serve
    from app.settings import Settings

    overrides = {k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None}
    settings = Settings(**overrides)
    try:
        check_backend(settings.backend)  # before anything starts: the reason, not a traceback
    except BackendUnavailable as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.dev_admin_key:
        from app.db import make_engine, upgrade
        from app.services.auth import create_key
        from app.tables import Role

        settings.data_dir.mkdir(parents=True, exist_ok=True)
        upgrade(settings.db_url())
        key = create_key(make_engine(settings.db_url()), Role.ADMIN, "dev")
        print(f"development admin key (shown once): {key}")
    serve(settings)
    return 0


def _cmd_cell(args: argparse.Namespace) -> int:
    from app.assembly import BackendUnavailable, check_backend
    from app.cellproc.config import HostConfig, host_config
    from app.cellproc.host import main
    from app.settings import Settings
    from sim.surfaces import SurfaceSpec, preset

    if args.owned:  # started by a server, which names everything
        surface = SurfaceSpec.model_validate_json(args.surface_json)
        cfg = HostConfig(
            cell_id=args.cell_id,
            socket_path=Path(args.socket),
            surface=surface,
            pacing=args.pacing,
            control_hz=args.control_hz,
            seed=args.seed,
            backend=args.backend,
            heartbeat_s=args.heartbeat_s,
            orphan_s=args.orphan_s,
            realtime=args.realtime,
            owned=True,
        )
    else:
        settings = Settings()
        try:
            surface = preset(args.surface or settings.surface)
        except (KeyError, ValueError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        cfg = host_config(settings, surface)
    try:
        check_backend(cfg.backend)
    except BackendUnavailable as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return main(cfg)


def _settings_engine() -> Any:
    from app.db import make_engine, upgrade
    from app.settings import Settings

    settings = Settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    upgrade(settings.db_url())
    return settings, make_engine(settings.db_url())


def _read_pin(args: argparse.Namespace) -> str | None:
    """The PIN for `keys create`: from standard input (--pin-stdin), typed twice (--pin), or
    none."""
    import getpass

    from app.services.auth import check_pin

    if args.pin_stdin:
        pin = sys.stdin.readline().strip()
    elif args.pin:
        pin = getpass.getpass("PIN (4 to 12 digits): ")
        if getpass.getpass("the same PIN again: ") != pin:
            raise SystemExit("the two PINs differ: nothing was created")
    else:
        return None
    try:
        return check_pin(pin)
    except ValueError as exc:
        raise SystemExit(f"{exc}: nothing was created") from None


def _cmd_keys(args: argparse.Namespace) -> int:
    from sqlmodel import Session, select

    from app.services.auth import KeyKind, create_key, revoke_key
    from app.tables import ApiKey, Role

    if args.keys_command == "create":
        pin = _read_pin(args)
        if pin is not None and args.system:
            raise SystemExit("a system signs in by its key only: --pin is for a person")
        _, engine = _settings_engine()
        kind = KeyKind.SYSTEM if args.system else KeyKind.PERSON
        key = create_key(engine, Role[args.role.upper()], args.name, kind=kind, pin=pin)
        print(key)
        detail = {"name": args.name, "role": args.role, "kind": kind.value, "pin_set": bool(pin)}
        _audit_cli(engine, "polishcell keys create", f"key {key[:10]}…", detail)
        return 0
    _, engine = _settings_engine()
    if args.keys_command == "revoke":
        try:
            row = revoke_key(engine, args.which)
        except LookupError as exc:
            print(f"polishcell keys revoke: {exc}", file=sys.stderr)
            return 1
        print(f"revoked key {row.id} ({row.prefix}…) of {row.name}")
        _audit_cli(
            engine, "polishcell keys revoke", f"key {row.id} ({row.prefix}…)", {"name": row.name}
        )
        return 0
    with Session(engine) as s:
        rows = s.exec(select(ApiKey).order_by(ApiKey.id)).all()  # type: ignore[arg-type]
        for r in rows:
            state = "revoked" if r.revoked else "active"
            pin = "PIN" if r.pin_hash else "-"
            print(
                f"{r.id}\t{r.prefix}…\t{Role(r.role).name.lower()}\t{r.kind}\t{pin}\t{state}"
                f"\t{r.name}"
            )
    return 0


def _audit_cli(engine: Any, action: str, target: str, detail: dict[str, Any]) -> None:
    """Record a change made on the command line in the audit log: by the account that ran it, on
    this host. A failure to record is said, and the change stands."""
    import getpass
    import socket

    from app.services import audit
    from app.settings import Settings

    try:
        user = getpass.getuser()
    except (OSError, KeyError):  # no login name in the environment or the password database
        user = audit.UNKNOWN
    try:
        audit.append(
            engine,
            Settings().cell_id,
            who=f"{user} (command line)",
            role=None,
            location="local",
            address=socket.gethostname(),
            via="cli",
            action=action,
            target=target,
            outcome="ok",
            detail=detail,
        )
    except Exception as exc:
        print(f"warning: done, but not recorded in the audit log: {exc}", file=sys.stderr)


def _cmd_audit(args: argparse.Namespace) -> int:
    from sqlalchemy import make_url
    from sqlalchemy.exc import SQLAlchemyError

    from app.db import make_engine
    from app.services.audit import verify
    from app.settings import Settings

    settings = Settings()
    cell = args.cell_id or settings.cell_id
    url = settings.db_url()
    shown = make_url(url).render_as_string(hide_password=True)
    database = make_url(url).database
    if url.startswith("sqlite") and database and not Path(database).exists():
        print(f"error: there is no database at {shown}", file=sys.stderr)
        return 2
    engine = make_engine(url)
    try:
        check = verify(engine, cell)
    except SQLAlchemyError as exc:
        print(f"error: cannot read the audit log at {shown}: {exc}", file=sys.stderr)
        return 2
    finally:
        engine.dispose()
    print(check.text(cell))
    return 0 if check.intact else 1


def _cmd_stations(args: argparse.Namespace) -> int:
    from sqlmodel import Session, select

    from app.services.auth import create_station, revoke_station
    from app.tables import Station

    settings, engine = _settings_engine()
    try:
        if args.stations_command == "add":
            token = create_station(engine, args.name)
            _audit_cli(engine, "polishcell stations add", f"station {args.name}", {})
            print(token)
            print(
                f"station {args.name!r}: open the console on it and enter this token once; its "
                f"address must also be in POLISHCELL_LOCAL_STATIONS (now "
                f"{','.join(settings.local_stations)})",
                file=sys.stderr,
            )
            return 0
        if args.stations_command == "revoke":
            row = revoke_station(engine, args.name)
            _audit_cli(engine, "polishcell stations revoke", f"station {row.name}", {})
            print(f"revoked station {row.name}")
            return 0
    except (LookupError, ValueError) as exc:
        print(f"polishcell stations {args.stations_command}: {exc}", file=sys.stderr)
        return 1
    with Session(engine) as s:
        for st in s.exec(select(Station).order_by(Station.id)).all():  # type: ignore[arg-type]
            print(f"{st.id}\t{'revoked' if st.revoked else 'active'}\t{st.name}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="polishcell", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="run a demonstration headless and write every tick")
    demo.add_argument(
        "--surface", default="whiteboard", help="whiteboard, chipboard, or a surface .json file"
    )
    demo.add_argument("--operator", choices=["expert", "naive"], default="expert")
    demo.add_argument("--cycles", type=_positive_int, default=5)
    demo.add_argument("--seed", type=int, default=1)
    demo.add_argument("--control-hz", type=_control_hz, default=500.0)
    demo.add_argument("--out", required=True, help="run file, .parquet or .csv")
    demo.add_argument(
        "--fault",
        type=_fault_arg,
        default=None,
        help="inject a simulated fault, as JSON (see sim/faults.py), e.g. "
        '\'{"fault": "spikes", "sensor": "handle", "magnitude_n": 60, "after_s": 2}\'; '
        "a fault the cell trips on ends the demonstration, its ticks kept up to the trip",
    )
    demo.set_defaults(fn=_cmd_demo)

    for name, helptext in (
        ("train", "train a force model on demonstration runs"),
        ("cv", "leave-one-trial-out cross-validation with both baselines"),
    ):
        cmd = sub.add_parser(name, help=helptext)
        cmd.add_argument("runs", nargs="+", help="run files written by `polishcell demo`")
        cmd.add_argument("--features", choices=["thesis", "nocopy"], default="nocopy")
        cmd.add_argument("--epochs", type=_epochs, default=200)
        cmd.add_argument("--seed", type=int, default=0)
        cmd.add_argument("--out", required=True)
        cmd.set_defaults(fn=_cmd_train if name == "train" else _cmd_cv)

    uc = sub.add_parser(
        "usecases", help="run the thesis's three use-cases headless and write a report"
    )
    uc.add_argument("--out", required=True, help="directory for report.json, .html, .md, PNGs")
    uc.add_argument(
        "--quick", action="store_true", help="fewer training epochs; every trial and run kept"
    )
    uc.add_argument("--seed", type=_seed, default=0)
    uc.add_argument("--control-hz", type=_control_hz, default=500.0)
    uc.set_defaults(fn=_cmd_usecases)

    srv = sub.add_parser(
        "serve",
        help="start the server, live, with the cell POLISHCELL_BACKEND names (sim)",
    )
    srv.add_argument("--host", default=None)
    srv.add_argument("--port", type=int, default=None)
    srv.add_argument(
        "--dev-admin-key", action="store_true", help="create an admin key and print it once"
    )
    srv.set_defaults(fn=_cmd_serve)

    cell = sub.add_parser(
        "cell",
        help="run the cell (the control loop) in a process of its own; a server attaches to it",
    )
    cell.add_argument("--surface", default=None, help="the workpiece it starts with (a preset)")
    cell.add_argument("--owned", action="store_true", help=argparse.SUPPRESS)
    cell.add_argument("--cell-id", default="cell-1", help=argparse.SUPPRESS)
    cell.add_argument("--socket", default="", help=argparse.SUPPRESS)
    hidden = argparse.SUPPRESS
    cell.add_argument("--pacing", choices=["live", "headless"], default="live", help=hidden)
    cell.add_argument("--control-hz", type=_control_hz, default=500.0, help=argparse.SUPPRESS)
    cell.add_argument("--seed", type=_seed, default=0, help=argparse.SUPPRESS)
    cell.add_argument("--backend", default="sim", help=argparse.SUPPRESS)
    cell.add_argument("--surface-json", default="", help=argparse.SUPPRESS)
    cell.add_argument("--heartbeat-s", type=float, default=0.25, help=argparse.SUPPRESS)
    cell.add_argument("--orphan-s", type=float, default=60.0, help=argparse.SUPPRESS)
    cell.add_argument(
        "--realtime", action=argparse.BooleanOptionalAction, default=True, help=argparse.SUPPRESS
    )
    cell.set_defaults(fn=_cmd_cell)

    keys = sub.add_parser("keys", help="API keys of named people and systems")
    keys_sub = keys.add_subparsers(dest="keys_command", required=True)
    kc = keys_sub.add_parser("create", help="create a key and print it once")
    kc.add_argument("--role", choices=["viewer", "operator", "engineer", "admin"], required=True)
    kc.add_argument(
        "--name",
        type=_name,
        required=True,
        help='the person or system the key belongs to, e.g. "A. Operator" or "MES line 3"',
    )
    kc.add_argument("--system", action="store_true", help="the key is a system's (the MES)")
    pin = kc.add_mutually_exclusive_group()
    pin.add_argument("--pin", action="store_true", help="ask for a PIN for local stations")
    pin.add_argument("--pin-stdin", action="store_true", help="read the PIN from standard input")
    kc.set_defaults(fn=_cmd_keys)
    keys_sub.add_parser(
        "list", help="every key: id, prefix, role, kind, PIN, state, name"
    ).set_defaults(fn=_cmd_keys)
    kr = keys_sub.add_parser("revoke", help="revoke a key (by id, prefix or name)")
    kr.add_argument("which")
    kr.set_defaults(fn=_cmd_keys)

    stations = sub.add_parser("stations", help="local stations reached over a network")
    st_sub = stations.add_subparsers(dest="stations_command", required=True)
    sa = st_sub.add_parser("add", help="add a station and print its token once")
    sa.add_argument("name", type=_name)
    sa.set_defaults(fn=_cmd_stations)
    st_sub.add_parser("list", help="every station").set_defaults(fn=_cmd_stations)
    sr = st_sub.add_parser("revoke", help="revoke a station's token")
    sr.add_argument("name")
    sr.set_defaults(fn=_cmd_stations)

    au = sub.add_parser("audit", help="the audit log")
    au_sub = au.add_subparsers(dest="audit_command", required=True)
    av = au_sub.add_parser(
        "verify",
        help="check the hash chain: exit 0 when intact, 1 naming the first entry edited or "
        "deleted, 2 when the log cannot be read",
    )
    av.add_argument("--cell-id", default=None, help="the cell's chain (default POLISHCELL_CELL_ID)")
    av.set_defaults(fn=_cmd_audit)

    bench = sub.add_parser("bench", help="benchmarks that print figures")
    bench.add_argument(
        "what",
        choices=["sim", "train", "inference", "server", "viewer", "dashboard", "soak", "loop"],
    )
    bench.add_argument("--control-hz", type=_control_hz, default=500.0)
    bench.add_argument(
        "--seconds",
        type=float,
        default=None,
        help="simulated seconds (20); dashboard, soak: wall (60)",
    )
    bench.add_argument("--repeats", type=_positive_int, default=3)
    bench.add_argument(
        "--db-rps",
        type=float,
        default=10.0,
        help="server: requests/s on routes that read the database (0: none)",
    )
    bench.add_argument(
        "--load",
        choices=["idle", "clients", "full"],
        default="idle",
        help="loop: a demonstration only; + 50 telemetry clients and 50 REST requests/s; "
        "+ two training jobs and a wrong-key flood",
    )
    bench.add_argument(
        "--minutes", type=float, default=2.0, help="loop: the measured window (wall)"
    )
    bench.add_argument(
        "--repo",
        default=None,
        help="loop: another checkout whose server to measure (e.g. a git worktree of the "
        "commit before a change)",
    )
    bench.add_argument(
        "--visit-3d",
        action="store_true",
        help="dashboard: open the 3D tab and leave it before measuring (from 10 s after)",
    )
    bench.add_argument("--json", action="store_true")
    bench.set_defaults(fn=_cmd_bench)
    return p


def _name(text: str) -> str:
    from app.services.names import check_name

    try:
        return check_name(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1 or v > 100:
        raise argparse.ArgumentTypeError(f"expected 1 to 100, got {v}")
    return v


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not 0 <= v < 2**31:
        raise argparse.ArgumentTypeError(f"expected 0 to 2147483647, got {v}")
    return v


def _epochs(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not 1 <= v <= 10000:
        raise argparse.ArgumentTypeError(f"expected 1 to 10000 epochs, got {v}")
    return v


def _control_hz(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a rate in Hz, got {text!r}") from None
    if not 125 <= v <= 1000 or abs(1000 / v - round(1000 / v)) > 1e-9:
        raise argparse.ArgumentTypeError(
            f"control rate must be 125–1000 Hz and a whole number of 1 ms physics steps per "
            f"tick (125, 200, 250, 500, 1000), got {text}"
        )
    return v


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.fn(args))


if __name__ == "__main__":
    raise SystemExit(main())
