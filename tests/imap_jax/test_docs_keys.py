"""docs/trainer.md names every Config key with its kind and every ALGO in the variants table:
a new key or variant without a row fails here (no JAX compile; reads the Config's fields)."""
import dataclasses
import re
from pathlib import Path

from imap_jax.algorithms import VARIANTS
from imap_jax.config import Config

DOC = Path(__file__).resolve().parents[2] / "docs" / "trainer.md"
KINDS = {"paper", "practice", "stabiliser", "experiment", "run"}


def _table(header: str):
    """Rows (lists of cells) of the markdown table whose header line starts with `header`."""
    lines = DOC.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split(" | ")])
    return rows


def test_every_config_field_has_a_row_with_its_kind():
    rows = _table("| key | kind | default | meaning |")
    documented = {}
    for row in rows:
        keys = [k.strip() for k in row[0].split(",")]
        kinds = [k.split(" ")[0] for k in row[1].split(" / ")]
        assert set(kinds) <= KINDS, f"row {row[0]}: kind {row[1]!r} not in {sorted(KINDS)}"
        assert len(kinds) in (1, len(keys)), f"row {row[0]}: {len(kinds)} kinds for {len(keys)} keys"
        for key in keys:
            documented[key] = row[1]
    derived = {f.name for f in dataclasses.fields(Config) if not f.init}
    fields = {f.name.upper() for f in dataclasses.fields(Config) if f.init} - {"ENV_OPTIONS"}
    assert "ENV_OPTIONS" not in documented and not derived & {k.lower() for k in documented}
    missing = sorted(fields - set(documented))
    assert not missing, f"Config keys without a row in docs/trainer.md: {missing}"
    unknown = sorted(set(documented) - fields)
    assert not unknown, f"rows for keys Config does not have: {unknown}"


def test_every_variant_has_a_row():
    rows = _table("| ALGO | reward source |")
    named = {re.search(r"`(\w+)`", row[0]).group(1) for row in rows}
    assert named == set(VARIANTS), (sorted(named), sorted(VARIANTS))
    for row in rows:
        variant = VARIANTS[re.search(r"`(\w+)`", row[0]).group(1)]
        assert f"`{variant.reward_source}`" in row[1], (variant.name, row[1])
        assert f"`{variant.policy_loss}`" in row[3], (variant.name, row[3])


def test_the_sections_table_lists_every_sections_keys():
    """docs/trainer.md's "Settings: one section per stage" table: one row per section with its
    module and exactly its keys, and the run's own keys in the Config row."""
    from imap_jax.config import SECTIONS

    rows = {row[0]: row for row in _table("| section | module | keys |")}
    for section in SECTIONS:
        row = rows.pop(section.__name__)
        assert row[1] == section.__module__.replace(".", "/") + ".py", row
        assert [k.strip() for k in row[2].split(",")] == [f.name.upper() for f in dataclasses.fields(section)], row
    own = [f.name.upper() for f in dataclasses.fields(Config) if f.init and f.name in vars(Config)["__annotations__"]]
    listed = [k.strip() for k in rows.pop("Config (the run's own)")[2].split(",")]
    assert listed == [k if k != "ENV_OPTIONS" else "ENV_*" for k in own]
    assert not rows, f"rows for no section: {sorted(rows)}"
