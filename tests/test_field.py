"""Field files (common.field): the JSON and CSV formats a user plans on, and every refusal with its reason."""

import json

import numpy as np
import pytest

from common.field import DEFAULT_MARGIN, MAX_PILES, FieldError, make_field, parse_field, read_field, write_field


def grid(nx=8, ny=6, pitch=0.05, z=0.0):
    """A hand-made square grid of pile tops (not common.terrain)."""
    return [[0.1 + i * pitch, 0.1 + j * pitch, z] for i in range(nx) for j in range(ny)]


def test_csv_with_header_comments_and_blank_lines(tmp_path):
    path = tmp_path / "course.csv"
    rows = grid()
    path.write_text("# my course\n\nx,y,z\n" + "\n".join(f"{x},{y},{z}" for x, y, z in rows) + "\n\n")
    field = read_field(str(path))
    assert field.n == len(rows) and field.kind == "file"
    np.testing.assert_allclose(field.piles, rows)  # the file's order: pile i is line i
    x0, x1, y0, y1 = field.bounds
    assert x0 == pytest.approx(0.1 - DEFAULT_MARGIN) and y1 == pytest.approx(0.35 + DEFAULT_MARGIN)


def test_csv_without_header(tmp_path):
    path = tmp_path / "bare.csv"
    path.write_text("\n".join(f"{x},{y},{z}" for x, y, z in grid()))
    assert read_field(str(path)).n == 48


def test_json_with_bounds_and_round_trip(tmp_path):
    data = {"schema": "hexapod-field", "version": 1, "piles": grid(), "bounds": [0.0, 1.0, 0.0, 0.5]}
    path = tmp_path / "f.json"
    path.write_text(json.dumps(data))
    field = read_field(str(path))
    assert field.bounds == (0.0, 1.0, 0.0, 0.5)
    write_field(str(tmp_path / "copy.json"), field)
    again = read_field(str(tmp_path / "copy.json"))
    np.testing.assert_array_equal(again.piles, field.piles)
    assert again.bounds == field.bounds and again.seed == field.seed  # equal content, equal field id
    write_field(str(tmp_path / "copy.csv"), field)
    np.testing.assert_allclose(read_field(str(tmp_path / "copy.csv")).piles, field.piles, atol=1e-6)


@pytest.mark.parametrize("piles, bounds, words", [
    (grid()[:5], None, "at least 6"),
    (grid() + [[np.nan, 0.2, 0.0]], None, "not finite"),
    (grid() + [grid()[3]], None, "duplicate piles: 3"),
    (grid() + [[0.105, 0.1, 0.0]], None, "overlapping piles"),
    (grid(), [0.0, 0.3, 0.0, 1.0], "outside the bounds"),
    (grid(), [0.0, 0.0, 0.0, 1.0], "x_min < x_max"),
    ([[x * 1000, y * 1000, z] for x, y, z in grid()], None, "millimetres"),
    ([[1, 2]] * 10, None, "triples"),
    ("not piles", None, "list of"),
])
def test_bad_fields_are_refused_with_the_reason(piles, bounds, words):
    with pytest.raises(FieldError, match=words):
        make_field(piles, bounds)


def test_too_many_piles():
    side = int(np.ceil(np.sqrt(MAX_PILES + 1)))
    with pytest.raises(FieldError, match=f"at most {MAX_PILES}"):
        make_field(grid(side, side), None)


@pytest.mark.parametrize("data, words", [
    ({"schema": "other", "version": 1, "piles": grid()}, "schema"),
    ({"schema": "hexapod-field", "version": 2, "piles": grid()}, "version"),
    ({"schema": "hexapod-field", "version": 1}, "no 'piles'"),
    ({"schema": "hexapod-field", "version": 1, "piles": grid(), "extra": 1}, "unknown entries"),
    ([1, 2, 3], "JSON object"),
])
def test_bad_json_documents(data, words):
    with pytest.raises(FieldError, match=words):
        parse_field(data)


def test_bad_files_name_the_file_and_line(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y,z\n0.1,0.1,0\n0.2,oops,0\n")
    with pytest.raises(FieldError, match=r"bad.csv: line 3"):
        read_field(str(bad))
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    with pytest.raises(FieldError, match="not valid JSON"):
        read_field(str(broken))
    with pytest.raises(FieldError, match="cannot read"):
        read_field(str(tmp_path / "missing.csv"))
