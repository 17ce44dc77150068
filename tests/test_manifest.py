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
    splits = [set(getattr(m.splits, s)) for s in ("train", "val", "test")]
    assert not (splits[0] & splits[2]) and not (splits[1] & splits[2])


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
                          ('label_schema_version = "1.1"', 'label_schema_version = "0.1"', "label_schema_version"),
                          ("test = []", "test = [0]", "both split")]:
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
