"""A run's samples for a page: named columns (stored and derived), min/max envelopes in equal time
buckets, and the in-contact path thinned so that force peaks survive. Pure numpy on the stored
rows; loading the rows is `app.services.runs`."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from controller.record import COL, COLUMNS


def _col(name: str) -> Callable[[np.ndarray], np.ndarray]:
    i = COL[name]
    return lambda rows: rows[:, i]


# Columns computed from the stored ones (DESIGN.md's signs: pressing down is F_z < 0).
DERIVED: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "fenv_n": lambda r: -r[:, COL["fenv_z"]],  # pressing force on the workpiece
    "fh_n": lambda r: -r[:, COL["fh_z"]],  # the human's normal force
    "fh_t": lambda r: np.hypot(r[:, COL["fh_x"]], r[:, COL["fh_y"]]),
    "speed": lambda r: np.sqrt(
        r[:, COL["vel_x"]] ** 2 + r[:, COL["vel_y"]] ** 2 + r[:, COL["vel_z"]] ** 2
    ),
    "fint_n": lambda r: -r[:, COL["fint_z"]],  # the flange's normal force
    "fenv_t": lambda r: np.hypot(r[:, COL["fenv_x"]], r[:, COL["fenv_y"]]),
}


def unit(name: str) -> str:
    """A column's unit, by what it holds: forces N, positions m, velocities m/s."""
    if name.startswith(("fh_", "fint_", "fenv_", "fref_", "fdelta_", "hand_", "contact_f")):
        return "N"
    if name.startswith(("pos_", "rel_")):
        return "m"
    if name.startswith(("vel_", "vcmd_")) or name == "speed":
        return "m/s"
    if name == "t_s":
        return "s"
    return ""


VALUES: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    **{name: _col(name) for name in COLUMNS},
    **DERIVED,
}


class ColumnError(ValueError):
    """Columns asked for that do not exist (or are derived where only stored ones may be)."""


def parse_columns(text: str | None, derived: bool) -> list[str]:
    """A comma list of column names, in order, each once; None: every stored column."""
    if text is None:
        return list(COLUMNS)
    names = list(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    if not names:
        raise ColumnError("no column named: give a comma list, e.g. fh_z,fenv_n")
    known = VALUES if derived else COL
    unknown = [n for n in names if n not in known]
    if unknown:
        asked_derived = [n for n in unknown if n in DERIVED]
        note = f" ({', '.join(asked_derived)}: derived, not stored)" if asked_derived else ""
        raise ColumnError(
            f"unknown column{'s' if len(unknown) > 1 else ''} {', '.join(unknown)}{note}; "
            f"the {'stored or derived' if derived else 'stored'} columns are {', '.join(known)}"
        )
    return names


class Envelope(NamedTuple):
    t0: float
    t1: float
    buckets: int
    rows_in_range: int
    full_rate: bool  # the samples themselves (no more of them than buckets)
    t_s: np.ndarray  # (k,) bucket starts, or the samples' times at full rate
    lo: dict[str, np.ndarray]  # column → (k,) minimum per bucket, NaN where empty
    hi: dict[str, np.ndarray]  # column → (k,) maximum per bucket


def envelope(rows: np.ndarray, columns: list[str], t0: float, t1: float, buckets: int) -> Envelope:
    """Split [t0, t1] into `buckets` equal time buckets; per bucket and column the least and the
    greatest sample (NaN samples ignored; NaN for a bucket with none), so a one-sample spike
    survives any bucketing. With no more samples in range than buckets: the samples themselves.
    `rows` in tick order (as stored)."""
    t = rows[:, COL["t_s"]]
    # Rows are in tick order: the range is one slice (a view, not a copy).
    inr = rows[int(np.searchsorted(t, t0, "left")) : int(np.searchsorted(t, t1, "right"))]
    return _bucketed(inr, inr[:, COL["t_s"]], columns, t0, t1, buckets)


def _bucketed(
    inr: np.ndarray, xs: np.ndarray, columns: list[str], x0: float, x1: float, buckets: int
) -> Envelope:
    """The envelope of the rows `inr`, at `xs` (ascending) on the axis, over [x0, x1]."""
    n = len(inr)
    if n <= buckets:
        values = {c: VALUES[c](inr) for c in columns}
        return Envelope(x0, x1, buckets, n, True, xs, values, values)
    width = (x1 - x0) / buckets
    if not width > 0.0:  # every sample at one place
        width = 1.0
    b = np.minimum(((xs - x0) / width).astype(np.int64), buckets - 1)
    starts = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
    present = b[starts]
    lo: dict[str, np.ndarray] = {}
    hi: dict[str, np.ndarray] = {}
    for c in columns:
        v = VALUES[c](inr)
        lo[c] = np.full(buckets, math.nan)
        hi[c] = np.full(buckets, math.nan)
        with np.errstate(invalid="ignore"):
            lo[c][present] = np.fmin.reduceat(v, starts)
            hi[c][present] = np.fmax.reduceat(v, starts)
    return Envelope(x0, x1, buckets, n, False, x0 + width * np.arange(buckets), lo, hi)


def cycle_axis(rows: np.ndarray, center_xy: tuple[float, float], direction: int) -> np.ndarray:
    """Each sample's place along the circle in cycles: the turns about the circle's centre, in
    the run's direction, from its first sample in contact (0 there); NaN before it. Runs put on
    this axis are aligned by cycle, whatever their speed and start."""
    x = np.full(len(rows), math.nan)
    touching = np.flatnonzero(rows[:, COL["in_contact"]] > 0.5)
    if not touching.size:
        return x
    k = int(touching[0])
    raw = np.arctan2(rows[k:, COL["pos_y"]] - center_xy[1], rows[k:, COL["pos_x"]] - center_xy[0])
    # Unwrapped over the finite samples only: one NaN position would carry into all after it.
    ok = np.flatnonzero(np.isfinite(raw))
    if not ok.size:
        return x
    ang = np.unwrap(raw[ok])
    x[k + ok] = direction * (ang - ang[0]) / (2 * math.pi)
    return x


def envelope_over(
    x: np.ndarray, rows: np.ndarray, columns: list[str], x0: float, x1: float, buckets: int
) -> Envelope:
    """`envelope` on another axis than time: `x` per sample (NaN: off the axis), which need not
    grow monotonically (a tool that jitters back along the circle). Buckets are equal in x; at
    full rate the samples come sorted by x."""
    keep = np.flatnonzero(np.isfinite(x) & (x >= x0) & (x <= x1))
    order = keep[np.argsort(x[keep], kind="stable")]
    return _bucketed(rows[order], x[order], columns, x0, x1, buckets)


class ContactPath(NamedTuple):
    n_contact: int  # in-contact samples in the run
    x_m: np.ndarray  # (k,) workpiece frame, as the console's live map draws it
    y_m: np.ndarray
    fenv_n: np.ndarray  # (k,) pressing force at each point (N)


def contact_path(rows: np.ndarray, buckets: int) -> ContactPath:
    """The in-contact samples in `buckets` consecutive groups of (nearly) equal size, keeping
    from each the sample with the largest pressing force: peaks survive the thinning."""
    contact = rows[rows[:, COL["in_contact"]] > 0]
    n = len(contact)
    fn = DERIVED["fenv_n"](contact)
    if n > buckets:
        group = np.repeat(np.arange(buckets), np.diff(np.linspace(0, n, buckets + 1).astype(int)))
        key = np.where(np.isnan(fn), -np.inf, fn)
        # Within each group the largest force first; take each group's first.
        order = np.lexsort((-key, group))
        first = np.flatnonzero(np.r_[True, group[order][1:] != group[order][:-1]])
        keep = np.sort(order[first])
        contact, fn = contact[keep], fn[keep]
    return ContactPath(n, contact[:, COL["pos_x"]], contact[:, COL["pos_y"]], fn)


def finite_list(values: np.ndarray) -> list[float | None]:
    """Floats for JSON, None where not finite."""
    return [v if math.isfinite(v) else None for v in values.tolist()]
