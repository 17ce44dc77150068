"""BDDL -> TaskSpec on LIBERO's bundled files (no simulator)."""

import json
import subprocess
import sys

import pytest

from srwm.labeling.bddl import BDDLError, UnsupportedPredicate, parse_bddl
from srwm.labeling.taskspec import TaskSpec

SUITES = ["libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90"]


def _files(root, suite):
    return sorted((root / suite).glob("*.bddl"))


def test_all_130_files_parse_and_match_libero_reader(bddl_root):
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    n = 0
    for suite in SUITES:
        files = _files(bddl_root, suite)
        assert len(files) == (90 if suite == "libero_90" else 10)
        for f in files:
            spec = parse_bddl(f)
            ref = robosuite_parse_problem(str(f))
            n += 1
            assert [[lf.predicate, *lf.args] for lf in spec.goal_leaves] == ref["goal_state"], f
            assert set(spec.regions) == set(ref["regions"]), f
            assert spec.language == " ".join(ref["language_instruction"]), f
            ref_objs = {o: c for c, names in ref["objects"].items() for o in names}
            ref_fix = {o: c for c, names in ref["fixtures"].items() for o in names}
            assert spec.objects == ref_objs and spec.fixtures == ref_fix, f
            assert all(lf.desired for lf in spec.goal_leaves)
            assert TaskSpec.from_json(spec.to_json()) == spec
    assert n == 130


def _leaf_form(spec, leaf):
    if leaf.kind == "fixture":
        return (leaf.predicate, leaf.fixture.kind)
    g = leaf.goal
    if g in spec.objects:
        return (leaf.predicate, "object", spec.objects[g])
    r = spec.regions[g]
    return (leaf.predicate, r.kind, (spec.objects | spec.fixtures)[r.target])


def test_goal_forms_and_role_bindings(bddl_root):
    seen = {}
    for suite in SUITES:
        for f in _files(bddl_root, suite):
            spec = parse_bddl(f)
            for leaf in spec.goal_leaves:
                seen.setdefault(_leaf_form(spec, leaf), (spec, leaf))
    # one of each goal form of the four evaluation suites + libero_90's TurnOff
    expected = [
        ("on", "object", "plate"),
        ("on", "table_zone", "table"),
        ("on", "fixture_site", "flat_stove"),
        ("on", "fixture_site", "wooden_cabinet"),
        ("on", "fixture_site", "wine_rack"),
        ("in", "object_site", "basket"),
        ("in", "fixture_site", "desk_caddy"),
        ("in", "fixture_site", "wooden_cabinet"),
        ("in", "fixture_site", "microwave"),
        ("open", "drawer"),
        ("close", "drawer"),
        ("close", "microwave"),
        ("turnon", "stove"),
        ("turnoff", "stove"),
    ]
    for form in expected:
        assert form in seen, f"goal form {form} not found"
        spec, leaf = seen[form]
        if leaf.kind == "relation":
            assert leaf.target == leaf.args[0] and leaf.goal == leaf.args[1]
            assert leaf.target in spec.objects, (form, leaf)
        else:
            assert leaf.target == leaf.args[0]
            assert leaf.goal == {"open": "open", "close": "closed", "turnon": "on", "turnoff": "off"}[leaf.predicate]


def test_conjunctions_of_libero_10(bddl_root):
    sizes = []
    for f in _files(bddl_root, "libero_10"):
        spec = parse_bddl(f)
        assert spec.goal.op == "and"
        assert [c.leaf for c in spec.goal.children] == list(range(spec.n_leaves))
        sizes.append(spec.n_leaves)
    assert max(sizes) >= 2 and sizes.count(2) >= 5


def test_fixture_joints_resolved_from_assets(bddl_root):
    from srwm.labeling.fixtures import resolve_fixture_joints

    spec = resolve_fixture_joints(parse_bddl(bddl_root / "libero_goal" / "open_the_middle_drawer_of_the_cabinet.bddl"))
    (leaf,) = spec.goal_leaves
    assert leaf.fixture.body == "wooden_cabinet_1" and leaf.fixture.kind == "drawer"
    assert leaf.fixture.joints == ("wooden_cabinet_1_middle_level",)
    spec = resolve_fixture_joints(parse_bddl(bddl_root / "libero_goal" / "turn_on_the_stove.bddl"))
    assert "flat_stove_1_button" in spec.goal_leaves[0].fixture.joints


def test_task_name_is_not_used(bddl_root, tmp_path):
    """Renaming the file changes nothing but the recorded name: semantics come from the content."""
    src = bddl_root / "libero_goal" / "turn_on_the_stove.bddl"
    dst = tmp_path / "put_the_bowl_in_the_drawer.bddl"
    dst.write_text(src.read_text())
    a, b = parse_bddl(src), parse_bddl(dst)
    assert a.goal_leaves == b.goal_leaves and a.regions == b.regions and a.bddl_sha256 == b.bddl_sha256


def test_unsupported_predicate_names_predicate_file_and_line(bddl_root, tmp_path):
    text = (bddl_root / "libero_goal" / "turn_on_the_stove.bddl").read_text()
    bad = tmp_path / "bad.bddl"
    bad.write_text(text.replace("(Turnon flat_stove_1)", "(Heat flat_stove_1)"))
    line = next(i for i, s in enumerate(bad.read_text().splitlines(), 1) if "Heat" in s)
    with pytest.raises(UnsupportedPredicate) as e:
        parse_bddl(bad)
    assert e.value.predicate == "heat" and e.value.line == line
    assert str(bad) in str(e.value) and f":{line}:" in str(e.value) and "'heat'" in str(e.value)


@pytest.mark.parametrize("mutate,needle", [
    (lambda s: s[: len(s) // 2], "truncated"),
    (lambda s: "hello world\n", "not a BDDL file"),
    (lambda s: s.replace("(:goal", "(:goals"), "missing :goal"),
    (lambda s: s.replace("(Turnon flat_stove_1)", "(Turnon flat_stove_9)"), "flat_stove_9"),
    (lambda s: s + ")", "unbalanced"),
])
def test_malformed_files_get_clear_errors(bddl_root, tmp_path, mutate, needle):
    text = (bddl_root / "libero_goal" / "turn_on_the_stove.bddl").read_text()
    f = tmp_path / "broken.bddl"
    f.write_text(mutate(text))
    with pytest.raises(BDDLError) as e:
        parse_bddl(f)
    assert str(f) in str(e.value) and needle in str(e.value)


def test_binary_file_is_not_bddl(tmp_path):
    f = tmp_path / "x.bddl"
    f.write_bytes(b"\x89PNG\x00\xff\xfe")
    with pytest.raises(BDDLError, match="not a BDDL file"):
        parse_bddl(f)


def test_cli_parse_json_and_error_exit(bddl_root, tmp_path):
    f = bddl_root / "libero_10" / "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it.bddl"
    out = subprocess.run([sys.executable, "-m", "srwm.cli.label", "parse", str(f), "--json"],
                         capture_output=True, text=True, check=True).stdout
    d = json.loads(out)
    assert [lf["predicate"] for lf in d["goal_leaves"]] == ["turnon", "on"]
    assert d["goal_leaves"][0]["fixture"]["joints"][0] == "flat_stove_1_button"
    every = [str(p) for suite in SUITES for p in _files(bddl_root, suite)]
    out = subprocess.run([sys.executable, "-m", "srwm.cli.label", "parse", *every],
                         capture_output=True, text=True, check=True).stdout
    assert sum(line.startswith("task ") for line in out.splitlines()) == 130
    assert out.count("turnoff(flat_stove_1)") >= 2  # libero_90's TurnOff, goal line + leaf line
    bad = tmp_path / "t.bddl"
    bad.write_text(f.read_text()[:300])
    r = subprocess.run([sys.executable, "-m", "srwm.cli.label", "parse", str(bad)], capture_output=True, text=True)
    assert r.returncode == 2 and str(bad) in r.stderr and "Traceback" not in r.stderr


def test_lenient_parse_keeps_unsupported_leaf_masked(bddl_root, tmp_path):
    text = (bddl_root / "libero_10" / "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it.bddl").read_text()
    bad = tmp_path / "heat.bddl"
    bad.write_text(text.replace("(Turnon flat_stove_1)", "(Heat flat_stove_1)"))
    spec = parse_bddl(bad, strict=False)
    heat, on = spec.goal_leaves
    assert not heat.supported and heat.predicate == "heat" and heat.kind == "unsupported"
    assert on.supported and on.predicate == "on"
