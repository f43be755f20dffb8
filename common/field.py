"""Pile fields from files: the `hexapod-field` JSON format and plain CSV, read and validated.

JSON (metres; "bounds" optional, default the piles' extent plus DEFAULT_MARGIN on every side):

    {"schema": "hexapod-field", "version": 1,
     "piles": [[x, y, z], ...],
     "bounds": [x_min, x_max, y_min, y_max]}

CSV: one pile top per line, `x,y,z` in metres; the first line that is not three numbers, before any pile, is a
header (skipped); blank lines and lines starting with '#' are ignored. Bounds are the default ones.

A field is a `common.terrain.Terrain` of kind FILE_KIND whose piles keep the file's order (pile i of a plan is
line / entry i of the file). `read_field` and `parse_field` raise `FieldError` (a ValueError) naming the first
problem: not finite, duplicate or overlapping piles (centres closer than two pile radii,
TerrainConfig.pile_radius), piles outside the bounds, fewer than MIN_PILES or more than MAX_PILES piles,
coordinates beyond MAX_COORD. Whether a start stance is reachable depends on the robot: the planner checks that
(`deploy.planning`).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os

import numpy as np

from common.config import TerrainConfig
from common.terrain import Terrain

SCHEMA = "hexapod-field"
VERSION = 1
FILE_KIND = "file"
"""`Terrain.kind` of a field read from a file."""
DEFAULT_MARGIN = 0.05
"""Metres added on every side of the piles' extent when a field gives no bounds (the CoM stays inside the
bounds; it sits over its stance feet, so a few centimetres is enough)."""
MIN_PILES = 6
"""A start stance needs three piles and its first step three more."""
MAX_PILES = 3000
"""Most piles a field may have: the policy's graph has one node per pile and the pile graph is built densely
(O(n²) memory, 72 MB at this size); a 2.4 × 2.4 m field at the training density holds 2,400."""
MAX_COORD = 100.0
"""Largest |coordinate| in metres: a larger value is a unit mistake (millimetres), not a field."""


class FieldError(ValueError):
    """A field file or field message that cannot be planned on; the message says why."""


def parse_field(data, pile_radius: float = TerrainConfig.pile_radius) -> Terrain:
    """A validated field from the JSON format's object (a dict)."""
    if not isinstance(data, dict):
        raise FieldError(f"a field is a JSON object, got {type(data).__name__}")
    if data.get("schema") != SCHEMA:
        raise FieldError(f"schema must be {SCHEMA!r}, got {data.get('schema')!r}")
    if data.get("version") != VERSION:
        raise FieldError(f"version must be {VERSION}, got {data.get('version')!r}")
    unknown = set(data) - {"schema", "version", "piles", "bounds", "name"}
    if unknown:
        raise FieldError(f"unknown entries {sorted(unknown)}")
    if "piles" not in data:
        raise FieldError("no 'piles' entry")
    return make_field(data["piles"], data.get("bounds"), pile_radius)


def read_field(path: str, pile_radius: float = TerrainConfig.pile_radius) -> Terrain:
    """A validated field from a `hexapod-field` JSON file or a CSV file (by content: JSON starts with '{')."""
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read(64 * MAX_PILES * 3 + 4096)
            if f.read(1):
                raise FieldError(f"{path}: larger than a field of {MAX_PILES} piles can be")
    except (OSError, UnicodeDecodeError) as exc:
        raise FieldError(f"{path}: cannot read ({exc})") from None
    try:
        if text.lstrip().startswith("{"):
            try:
                data = json.loads(text)
            except json.JSONDecodeError as exc:
                raise FieldError(f"not valid JSON: {exc}") from None
            return parse_field(data, pile_radius)
        return make_field(_csv_rows(text), None, pile_radius)
    except FieldError as exc:
        raise FieldError(f"{os.path.basename(path)}: {exc}") from None


def _csv_rows(text: str) -> list[list[float]]:
    rows, header = [], False
    for n, row in enumerate(csv.reader(io.StringIO(text)), start=1):
        cells = [c.strip() for c in row]
        if not cells or not any(cells) or cells[0].startswith("#"):
            continue
        try:
            values = [float(c) for c in cells]
        except ValueError:
            if not rows and not header:  # the first line that is not a comment may be a header
                header = True
                continue
            raise FieldError(f"line {n}: expected three numbers x,y,z, got {','.join(cells)!r}") from None
        if len(values) != 3:
            raise FieldError(f"line {n}: expected three numbers x,y,z, got {len(values)}")
        rows.append(values)
    return rows


def make_field(piles, bounds=None, pile_radius: float = TerrainConfig.pile_radius) -> Terrain:
    """A validated field from pile tops (n, 3) and optional bounds (x_min, x_max, y_min, y_max), metres."""
    try:
        p = np.array(piles, dtype=float)
    except (TypeError, ValueError):
        raise FieldError("piles must be a list of [x, y, z] numbers") from None
    if p.ndim != 2 or p.shape[1] != 3:
        raise FieldError(f"piles must be a list of [x, y, z] triples, got shape {p.shape}")
    n = len(p)
    if n < MIN_PILES:
        raise FieldError(f"{n} piles: a field needs at least {MIN_PILES} (a start stance and its first step)")
    if n > MAX_PILES:
        raise FieldError(f"{n} piles: at most {MAX_PILES} are supported (the policy's pile graph)")
    bad = np.flatnonzero(~np.isfinite(p).all(axis=1))
    if len(bad):
        raise FieldError(f"pile {bad[0]} is not finite: {p[bad[0]].tolist()}")
    far = np.flatnonzero(np.abs(p).max(axis=1) > MAX_COORD)
    if len(far):
        raise FieldError(f"pile {far[0]} at {p[far[0]].tolist()} is beyond ±{MAX_COORD:g} m: coordinates are "
                         "metres (millimetres given?)")
    _check_spacing(p, pile_radius)
    if bounds is None:
        m = DEFAULT_MARGIN
        b = (p[:, 0].min() - m, p[:, 0].max() + m, p[:, 1].min() - m, p[:, 1].max() + m)
    else:
        try:
            b = tuple(float(v) for v in bounds)
        except (TypeError, ValueError):
            raise FieldError("bounds must be four numbers [x_min, x_max, y_min, y_max]") from None
        if len(b) != 4 or not all(math.isfinite(v) for v in b) or not (b[0] < b[1] and b[2] < b[3]):
            raise FieldError(f"bounds must be four finite numbers x_min < x_max, y_min < y_max, got {list(bounds)}")
        out = np.flatnonzero((p[:, 0] < b[0]) | (p[:, 0] > b[1]) | (p[:, 1] < b[2]) | (p[:, 1] > b[3]))
        if len(out):
            raise FieldError(f"{len(out)} piles outside the bounds {list(b)}, the first pile {out[0]} at "
                             f"{p[out[0]].tolist()}")
    return Terrain(FILE_KIND, field_seed(p, b), p, b)


def _check_spacing(p: np.ndarray, radius: float) -> None:
    """Raise on two piles at one place or closer than two radii (their tops would overlap)."""
    order = np.argsort(p[:, 0], kind="stable")
    xs = p[order, 0]
    reach = 2.0 * radius
    for a in range(len(order)):  # neighbours within `reach` along x, then the true distance
        hi = np.searchsorted(xs, xs[a] + reach, side="right")
        if hi <= a + 1:
            continue
        i, js = order[a], order[a + 1: hi]
        d = np.linalg.norm(p[js, :2] - p[i, :2], axis=1)
        close = np.flatnonzero(d < reach)
        if len(close):
            j = js[close[0]]
            i, j = min(i, j), max(i, j)
            what = "duplicate piles" if d[close[0]] < 1e-6 else (
                f"overlapping piles ({d[close[0]] * 1e3:.1f} mm apart, closer than two pile radii, "
                f"{reach * 1e3:.0f} mm)")
            raise FieldError(f"{what}: {i} at {p[i].tolist()} and {j} at {p[j].tolist()}")


def field_seed(piles: np.ndarray, bounds) -> int:
    """A 62-bit id of a field's content (its `Terrain.seed`, and the policy's field id): equal fields, equal ids."""
    h = hashlib.blake2b(np.ascontiguousarray(piles, dtype=np.float64).tobytes(), digest_size=8)
    h.update(np.asarray(bounds, dtype=np.float64).tobytes())
    return int.from_bytes(h.digest(), "little") >> 2


def field_dict(terrain: Terrain, name: str | None = None) -> dict:
    """The JSON format's object of a field (bounds included)."""
    out = {"schema": SCHEMA, "version": VERSION, "piles": terrain.piles.tolist(),
           "bounds": [float(v) for v in terrain.bounds]}
    if name:
        out["name"] = name
    return out


def write_field(path: str, terrain: Terrain, name: str | None = None) -> None:
    """Write a field as `hexapod-field` JSON (by a .json name) or CSV (anything else; bounds are not kept)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
        if path.endswith(".json"):
            json.dump(field_dict(terrain, name), f)
        else:
            f.write("x,y,z\n")
            f.writelines(f"{x:.6f},{y:.6f},{z:.6f}\n" for x, y, z in terrain.piles)
