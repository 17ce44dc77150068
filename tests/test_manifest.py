"""Data manifests: registered ones load; unknown keys, bad values and missing files fail clearly."""

from pathlib import Path

import pytest

from srwm.datasets.manifest import ManifestError, load_manifest
from srwm.datasets.schema import SCHEMA_VERSION

ROOT = Path(__file__).resolve().parents[1]
SMOKE = (ROOT / "data_manifests" / "smoke.toml").read_text()


@pytest.mark.parametrize("path", sorted((ROOT / "data_manifests").glob("*.toml")), ids=lambda p: p.stem)
def test_registered_manifests_load(path):
    m = load_manifest(path)
    assert m.name == path.stem
    assert m.label_schema_version == SCHEMA_VERSION
    assert m.init_splits() and len(m.hash()) == 64
    assert m.splits.placement == "sampled"  # training and validation never start from a test init
    assert not set(m.splits.train) & set(m.splits.val)


def _write(tmp_path, text, name="m.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_unknown_top_level_key_names_file_and_key(tmp_path):
    p = _write(tmp_path, SMOKE + "\nimage_sizes = 96\n")
    with pytest.raises(ManifestError) as e:
        load_manifest(p)
    assert str(p) in str(e.value) and "'image_sizes'" in str(e.value)


def test_unknown_nested_key_names_table(tmp_path):
    p = _write(tmp_path, SMOKE.replace("per_init = 1", "per_init = 1\nper_inti = 2"))
    with pytest.raises(ManifestError, match=r"unknown key 'per_inti' in \[episodes\]"):
        load_manifest(p)


def test_bad_values(tmp_path):
    for old, new, msg in [("fps = 10", "fps = 7", "fps 7"), ('source = "expert"', 'source = "magic"', "source"),
                          ("seed = 0", 'seed = "zero"', "seed must be int"),
                          ('label_schema_version = "1.2"', 'label_schema_version = "0.1"', "label_schema_version"),
                          ("val = []", "val = [0]", "seed 0 is in both split"),
                          ("train = [0]", "train = [10000]", "seed 10000 >= 10000"),
                          ('placement = "sampled"', 'placement = "random"', "splits.placement")]:
        with pytest.raises(ManifestError, match=msg):
            load_manifest(_write(tmp_path, SMOKE.replace(old, new)))


def test_missing_hdf5_file(tmp_path):
    text = SMOKE.replace('source = "expert"', 'source = "hdf5"') + '\n[hdf5]\npaths = ["demos/nope.hdf5"]\n'
    with pytest.raises(ManifestError, match=r"hdf5.paths: file not found: .*nope.hdf5"):
        load_manifest(_write(tmp_path, text))


def test_hash_ignores_comments_and_key_order(tmp_path):
    a = load_manifest(_write(tmp_path, SMOKE, "a.toml"))
    b = load_manifest(_write(tmp_path, "# another comment\n" + SMOKE.replace("seed = 0\n", "") .replace(
        'name = "smoke"', 'seed = 0\nname = "smoke"'), "b.toml"))
    assert a.hash() == b.hash()
    c = load_manifest(_write(tmp_path, SMOKE.replace("seed = 0", "seed = 1"), "c.toml"))
    assert c.hash() != a.hash()


def test_cli_rejects_unknown_key_without_writing(tmp_path, capsys):
    from srwm.cli.label import main

    man = tmp_path / "m.toml"
    man.write_text(SMOKE + "\nwrokers = 4\n")
    out = tmp_path / "out"
    assert main(["build", str(man), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "unknown key 'wrokers'" in err and str(man) in err
    assert not out.exists() and not (tmp_path / ".out.partial").exists()


def test_official_test_init_in_training_is_refused_and_nothing_written(tmp_path, capsys):
    from srwm.cli.label import main

    text = SMOKE.replace('placement = "sampled"', 'placement = "official"').replace("train = [0]", "train = [3]")
    man = _write(tmp_path, text)
    with pytest.raises(ManifestError) as e:
        load_manifest(man)
    assert str(man) in str(e.value) and "official init index 3" in str(e.value) and "libero_spatial" in str(e.value)
    out = tmp_path / "out"
    assert main(["build", str(man), "--out", str(out)]) == 2
    assert "official init index 3" in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / ".out.partial").exists()
    # the same index outside the test list is a legal official training init
    ok = load_manifest(_write(tmp_path, text.replace("test = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]", "test = [0, 1]"), "ok.toml"))
    assert ok.placement == "official" and ok.init_splits() == [("train", 3)]


def test_sampled_placements_plan_seeds_and_keep_test_inits_apart(tmp_path):
    from srwm.datasets.build_plan import plan_build

    m = load_manifest(_write(tmp_path, SMOKE.replace("val = []", "val = [7]")))
    assert m.require_success  # on by default for the expert
    eps = plan_build(m)[0].episodes
    assert [(e.split, e.placement, e.placement_seed, e.init_index) for e in eps] == \
        [("train", "sampled", 0, None), ("val", "sampled", 7, None)]
    assert all(e.split != "test" for e in eps)  # test inits are recorded, never built


def test_deviation_pool_beside_expert_episodes(tmp_path):
    from srwm.datasets.build_plan import plan_build

    text = SMOKE + '\n[deviation]\nseeds = [200, 201]\nkinds = ["early_release", "pause"]\n'
    eps = plan_build(load_manifest(_write(tmp_path, text)))[0].episodes
    dev = [e for e in eps if e.source == "deviation"]
    assert [(e.placement, e.placement_seed, e.split) for e in dev] == [("sampled", 200, "train"), ("sampled", 201, "train")]
    assert [e.variant for e in dev] == [0, 1]  # the deviation kinds cycle over the pool, not the global index
    with pytest.raises(ManifestError, match="deviation.seeds: seed 7 is also a placement of the other split"):
        load_manifest(_write(tmp_path, text.replace("val = []", "val = [7]").replace("[200, 201]", "[7]"), "c.toml"))


def test_expert_table_sets_the_expert_config_and_the_hash(tmp_path):
    from srwm.datasets.sources import make_source
    from srwm.labeling.sources.expert import ExpertConfig

    m = load_manifest(_write(tmp_path, SMOKE + "\n[expert]\nmax_attempts = 5\n"))
    src = make_source(m)
    assert ExpertConfig.from_dict(src.expert).max_attempts == 5 != ExpertConfig().max_attempts
    assert m.hash() != load_manifest(_write(tmp_path, SMOKE, "plain.toml")).hash()
    with pytest.raises(ManifestError, match=r"\[expert\]: unknown ExpertConfig key\(s\) \['max_atempts'\]"):
        load_manifest(_write(tmp_path, SMOKE + "\n[expert]\nmax_atempts = 5\n"))
    with pytest.raises(ManifestError, match=r"\[expert\] must be a table"):
        load_manifest(_write(tmp_path, SMOKE.replace('seed = 0', 'seed = 0\nexpert = 3')))
