"""The test split: ~10% per family, deterministic for a seed, never reshuffled."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from catalog.db import init_catalog
from catalog.models import Family, Material, get_family
from catalog.splits import assign_splits, split_key


def _add(catalog, family: str, codes: list[str], **kw) -> None:
    with catalog.session() as s:
        fam = get_family(s, family)
        new = [Material(code=c, family=fam) for c in codes]
        s.add_all(new)
        assign_splits(s, new, **kw)


def _splits(catalog) -> dict[str, str]:
    with catalog.session() as s:
        return dict(s.execute(select(Material.code, Material.split)).all())


def _tests_by_family(catalog) -> dict[str, int]:
    with catalog.session() as s:
        rows = s.execute(select(Family.name, Material.split).join(Material.family)).all()
    counts: dict[str, int] = {}
    for name, split in rows:
        counts[name] = counts.get(name, 0) + (split == "test")
    return counts


def test_about_a_tenth_of_each_family_goes_to_test(catalog):
    sizes = {"jersey": 40, "twill": 23, "leather": 7, "rib": 61}
    for family, n in sizes.items():
        _add(catalog, family, [f"{family}-{i:03d}" for i in range(n)])
    assert _tests_by_family(catalog) == {f: round(0.1 * n) for f, n in sizes.items()}


def test_a_batch_of_mixed_families_is_stratified(catalog):
    with catalog.session() as s:
        fams = {name: get_family(s, name) for name in ("pile", "satin")}
        new = [Material(code=f"{name}-{i}", family=fam) for name, fam in fams.items() for i in range(30)]
        s.add_all(new)
        assign_splits(s, new)
    assert _tests_by_family(catalog) == {"pile": 3, "satin": 3}


def test_the_smallest_keys_are_picked(catalog):
    codes = [f"J{i}" for i in range(50)]
    _add(catalog, "jersey", codes, seed=7)
    expected = set(sorted(codes, key=lambda c: split_key(7, c))[:5])
    assert {c for c, split in _splits(catalog).items() if split == "test"} == expected


def test_same_seed_same_split_other_seed_other_split(tmp_path):
    codes = [f"S{i}" for i in range(60)]
    picks = []
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        cat = init_catalog(str(tmp_path / f"{name}.db"))
        _add(cat, "satin", codes, seed=seed)
        picks.append({c for c, split in _splits(cat).items() if split == "test"})
        cat.close()
    assert len(picks[0]) == 6 and picks[0] == picks[1]
    assert picks[2] != picks[0]


def test_existing_materials_keep_their_split_as_more_arrive(catalog):
    _add(catalog, "twill", [f"T{i}" for i in range(30)])
    before = _splits(catalog)
    _add(catalog, "twill", [f"T{i}" for i in range(30, 55)])
    after = _splits(catalog)
    assert {c: after[c] for c in before} == before
    assert sum(s == "test" for s in after.values()) == round(0.1 * 55)


def test_a_smaller_fraction_later_never_moves_test_back(catalog):
    _add(catalog, "crepe", [f"C{i}" for i in range(20)], fraction=0.5)
    before = _splits(catalog)
    _add(catalog, "crepe", [f"C{i}" for i in range(20, 30)], fraction=0.1)
    after = _splits(catalog)
    assert {c: after[c] for c in before} == before
    assert all(after[f"C{i}"] == "pool" for i in range(20, 30))


def test_new_materials_marked_test_by_the_caller_are_reassigned(catalog):
    with catalog.session() as s:
        fam = get_family(s, "rib")
        new = [Material(code=f"R{i}", family=fam, split="test") for i in range(10)]
        s.add_all(new)
        assign_splits(s, new)
    assert sorted(_splits(catalog).values()).count("test") == 1


@pytest.mark.parametrize("fraction", [-0.1, 1.5])
def test_fraction_outside_unit_interval_is_refused(catalog, fraction):
    with pytest.raises(ValueError, match="fraction"):
        _add(catalog, "rib", ["R1"], fraction=fraction)
