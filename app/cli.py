"""The `polishcell` command line."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm


def _cmd_demo(args: argparse.Namespace) -> int:
    from app.headless import make_session, run_demonstration
    from app.runfile import RunFileError, write_run
    from sim.surfaces import UnknownSurfaceError

    out = Path(args.out)
    if out.suffix.lower() not in (".parquet", ".csv"):
        print(f"error: --out must end in .parquet or .csv, got {out.name!r}", file=sys.stderr)
        return 2
    try:
        session = make_session(args.surface, seed=args.seed, control_hz=args.control_hz)
    except UnknownSurfaceError as exc:
        print(f"error: {exc.args[0]}", file=sys.stderr)
        return 2
    bar = tqdm(
        total=args.cycles, unit="cycle", desc=f"{args.operator} on {args.surface}", leave=True
    )

    last = [0.0]

    def progress(cycles: float) -> None:
        now = time.monotonic()
        if now - last[0] >= 0.25:  # redraw a few times a second, not every tick
            last[0] = now
            bar.n = round(min(cycles, float(args.cycles)), 2)
            bar.refresh()

    rows, meta = run_demonstration(session, args.operator, args.cycles, args.seed, progress)
    bar.n = args.cycles
    bar.close()
    try:
        write_run(out, rows, meta)
    except RunFileError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {len(rows)} ticks ({meta['sim_duration_s']:.1f} s at {meta['control_hz']:g} Hz) to "
        f"{out}; ink removed {meta['ink_removed'] * 100:.1f} %; "
        f"{meta['sim_duration_s'] / max(meta['wall_s'], 1e-9):.1f}× real time"
    )
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "sim":
        from bench.sim import run as bench_sim

        report = bench_sim(control_hz=args.control_hz, seconds=args.seconds, repeats=args.repeats)
        print(json.dumps(report, indent=2) if args.json else report["text"])
        return 0
    print(f"error: unknown benchmark {args.what!r}", file=sys.stderr)
    return 2


def _cmd_serve(args: argparse.Namespace) -> int:
    from app.server import Settings, serve

    overrides = {k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None}
    serve(Settings(**overrides))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="polishcell", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="run a demonstration headless and write every tick")
    demo.add_argument("--surface", default="whiteboard")
    demo.add_argument("--operator", choices=["expert", "naive"], default="expert")
    demo.add_argument("--cycles", type=_positive_int, default=5)
    demo.add_argument("--seed", type=int, default=1)
    demo.add_argument("--control-hz", type=_control_hz, default=500.0)
    demo.add_argument("--out", required=True, help="run file, .parquet or .csv")
    demo.set_defaults(fn=_cmd_demo)

    srv = sub.add_parser("serve", help="start the server with the simulated cell, live")
    srv.add_argument("--host", default=None)
    srv.add_argument("--port", type=int, default=None)
    srv.set_defaults(fn=_cmd_serve)

    bench = sub.add_parser("bench", help="benchmarks that print figures")
    bench.add_argument("what", choices=["sim"])
    bench.add_argument("--control-hz", type=_control_hz, default=500.0)
    bench.add_argument("--seconds", type=float, default=20.0, help="simulated seconds")
    bench.add_argument("--repeats", type=_positive_int, default=3)
    bench.add_argument("--json", action="store_true")
    bench.set_defaults(fn=_cmd_bench)
    return p


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1 or v > 100:
        raise argparse.ArgumentTypeError(f"expected 1 to 100, got {v}")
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
