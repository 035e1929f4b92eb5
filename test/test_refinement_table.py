"""The refinement's parameters have one table, include/insmos/refinement_parameters.def (the C++
struct, loader, range checks, ROS overrides, dynamic_reconfigure and diagnostics are generated
from it): what is written elsewhere is held to it here."""
import re
from pathlib import Path

from insmos_train.refinement import DEFAULTS

ROOT = Path(__file__).resolve().parents[1]
ROW = re.compile(r'^INSMOS_REFINEMENT_PARAMETER\((\w+), (double|int), ([^,]+), ([^,]+), ([^,]+), (true|false), "(.*)"\)$')


def table() -> list[dict]:
    """The rows of refinement_parameters.def, in order (cfg/InsMOS.cfg reads it the same way)."""
    rows = []
    for line in (ROOT / "include/insmos/refinement_parameters.def").read_text().splitlines():
        if line.startswith("INSMOS_REFINEMENT_PARAMETER("):
            m = ROW.match(line)
            assert m, f"not in the one-line form: {line}"
            name, kind, default, low, high, optional, doc = m.groups()
            cast = float if kind == "double" else int
            rows.append(dict(name=name, type=cast, default=cast(default), low=float(low), high=float(high),
                             optional=optional == "true", doc=doc))
    return rows


def test_the_table_is_well_formed():
    rows = table()
    assert [r["name"] for r in rows][:6] == ["alpha0", "alpha1", "beta0", "beta1", "theta0", "theta1"]
    assert len({r["name"] for r in rows}) == len(rows)
    for r in rows:
        assert r["low"] <= r["default"] <= r["high"], r["name"]
        assert r["doc"] and len(r["doc"]) < 120, r["name"]


def test_python_defaults_are_the_table():
    rows = table()
    assert list(DEFAULTS) == [r["name"] for r in rows]  # same names, same order
    for r in rows:
        assert type(DEFAULTS[r["name"]]) is r["type"], r["name"]
        assert DEFAULTS[r["name"]] == r["default"], r["name"]


def test_the_yaml_lists_every_threshold_with_its_default():
    text = (ROOT / "config/insmos.yaml").read_text()
    for r in table():
        m = re.search(rf"^# {r['name']}: (\S+)", text, re.M)
        assert m, f"config/insmos.yaml lacks '# {r['name']}: ...'"
        assert r["type"](float(m.group(1))) == r["default"], r["name"]


def test_the_ros_docs_name_every_threshold_and_its_range():
    text = (ROOT / "docs/ROS.md").read_text()
    for r in table():
        row = next((line for line in text.splitlines() if line.startswith("|") and f"`{r['name']}`" in line), None)
        assert row, f"docs/ROS.md's parameter table lacks {r['name']}"
        assert f"[{r['low']:g}, {r['high']:g}]" in row, row
