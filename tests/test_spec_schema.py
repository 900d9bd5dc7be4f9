"""SPEC.md's metadata tables list every FlatBuffers table's fields in schema order (SPEC.md §3, "Field ids"), so a
reader written from SPEC.md alone finds each field in its vtable slot.  Checked against format/vforest.fbs."""

from __future__ import annotations

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def schema_fields() -> dict[str, list[str]]:
    fbs = (ROOT / "format" / "vforest.fbs").read_text(encoding="utf-8")
    out = {}
    for m in re.finditer(r"^table (\w+) \{(.*?)^\}", fbs, re.S | re.M):
        out[m.group(1)] = [f.group(1) for line in m.group(2).splitlines()
                           if (f := re.match(r"\s*(\w+)\s*:", line.split("//")[0]))]
    return out


def spec_fields(tables: set[str]) -> dict[str, list[tuple[str, str]]]:
    """Per table, (field name, the row's '#' cell or '') in the order SPEC.md lists them: the rows after a
    ``| **Table** |`` row, up to the next bold row or the end of the markdown table."""
    out: dict[str, list[tuple[str, str]]] = {}
    current = None
    for line in (ROOT / "SPEC.md").read_text(encoding="utf-8").splitlines():
        if not line.startswith("|"):
            current = None
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        bold = re.fullmatch(r"\*\*([\w.]+)\*\*", cells[0])
        if bold:
            current = bold.group(1) if bold.group(1) in tables else None
            if current:
                out.setdefault(current, [])
            continue
        names = [n.strip().strip("`") for n in cells[0].split(",")]
        if current and all(re.fullmatch(r"\w+", n) for n in names):
            number = cells[1] if len(cells) > 1 and re.fullmatch(r"\d+", cells[1]) else ""
            out[current] += [(n, number) for n in names]
    return out


def test_spec_lists_every_table_s_fields_in_schema_order():
    schema = schema_fields()
    assert {"Bundle", "Cluster", "LocalFeatureConfig", "ClusterGuests"} <= set(schema)
    spec = spec_fields(set(schema))
    for table, fields in schema.items():
        listed = [name for name, _ in spec.get(table, [])]
        assert listed == fields, f"SPEC.md lists table {table}'s fields as {listed}; vforest.fbs has {fields}"
        for position, (name, number) in enumerate(spec[table]):
            assert number in ("", str(position)), f"SPEC.md gives {table}.{name} id {number}; it is field {position}"


def test_the_check_sees_a_misordered_table(tmp_path, monkeypatch):
    """The parser is not vacuous: SPEC.md as it stood before rootsift and descriptor_dim were put in order fails."""
    text = (ROOT / "SPEC.md").read_text(encoding="utf-8")
    rootsift = next(line for line in text.splitlines() if line.startswith("| rootsift |"))
    dim = next(line for line in text.splitlines() if line.startswith("| descriptor_dim |"))
    swapped = text.replace(rootsift, "\0").replace(dim, rootsift).replace("\0", dim)
    (tmp_path / "SPEC.md").write_text(swapped, encoding="utf-8")
    (tmp_path / "format").mkdir()
    (tmp_path / "format" / "vforest.fbs").write_text((ROOT / "format" / "vforest.fbs").read_text(encoding="utf-8"))
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    schema = schema_fields()
    listed = [name for name, _ in spec_fields(set(schema))["LocalFeatureConfig"]]
    assert listed != schema["LocalFeatureConfig"] and listed[3:5] == ["descriptor_dim", "rootsift"]
