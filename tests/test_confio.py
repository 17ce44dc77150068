"""One config mechanism (srwm/confio.py): the unknown-key error every config kind raises, and the one
config hash, whose two encodings keep every registered hash as it was."""

import hashlib
import json

import pytest

from srwm.confio import check_keys, config_hash
from srwm.eval.tables.specs import SpecError, table_spec_from_dict
from srwm.model.config import ModelConfig, cpu_config
from srwm.train.config import load_train_config

SPEC = {"table": "1", "kind": "success", "title": "t", "label_headers": ["Rule"],
        "columns": [{"id": "libero_object", "suite": "libero_object"}],
        "rows": [{"label": "Candidate 0", "run": "r", "rule": "candidate0", "variant": "srwm"}]}


def test_check_keys_names_file_table_and_key():
    check_keys({"a": 1}, {"a", "b"}, "t", "f.toml")
    with pytest.raises(ValueError, match=r"f.toml: unknown key 'c' in \[t\] \(allowed: a, b\)"):
        check_keys({"a": 1, "c": 2}, {"a", "b"}, "t", "f.toml")
    with pytest.raises(KeyError, match=r"f.toml: \[t\] must be a table"):
        check_keys([1], {"a"}, "t", "f.toml", KeyError)


def test_config_hash_keeps_both_registered_encodings():
    d = {"b": [1, 2], "a": {"y": 1.5, "x": "s"}}
    assert config_hash(d) == hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()
    assert config_hash(d, compact=True) == hashlib.sha256(
        json.dumps(d, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    assert config_hash(d) != config_hash(d, compact=True)


@pytest.mark.parametrize("where, patch", [
    ("table", {"titel": "x"}),
    ("columns[0]", {"columns": [{"id": "libero_object", "suite": "libero_object", "metrc": "success"}]}),
    ("rows[0]", {"rows": [{"label": "Candidate 0", "run": "r", "rule": "candidate0", "varient": "srwm"}]}),
])
def test_table_specs_refuse_unknown_keys(where, patch):
    table_spec_from_dict(SPEC, "spec.toml")
    key = next(iter(patch)) if where == "table" else next(k for k in patch[next(iter(patch))][0] if k not in (
        "id", "suite", "label", "run", "rule"))
    with pytest.raises(SpecError, match=rf"spec.toml: unknown key '{key}' in \[{where.replace('[', chr(92) + '[')}"):
        table_spec_from_dict({**SPEC, **patch}, "spec.toml")


def test_model_config_round_trips_and_refuses_unknown_keys():
    cfg = cpu_config()
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    bad = cfg.to_dict()
    bad["flow"] = {**bad["flow"], "stepz": 3}
    with pytest.raises(ValueError, match=r"ckpt/config.json: unknown key 'stepz' in \[model_config.flow\]"):
        ModelConfig.from_dict(bad, "ckpt/config.json")


def test_train_config_nested_tables_refuse_unknown_keys(tmp_path):
    bad = tmp_path / "run.toml"
    bad.write_text('variant = "srwm"\n[acceptance]\nmin_rank_ac = 0.5\n')
    with pytest.raises(ValueError, match=r"run.toml: unknown key 'min_rank_ac' in \[acceptance\]"):
        load_train_config(bad)


@pytest.mark.parametrize("body, msg", [
    ('batch_size = "16"\n', r"run.toml: batch_size must be int, got '16'"),
    ('max_minutes = "ten"\n', r"run.toml: max_minutes must be float"),
    ('[acceptance]\nmin_rank_acc = "high"\n', r"run.toml: acceptance.min_rank_acc must be float"),
])
def test_train_config_values_are_type_checked(tmp_path, body, msg):
    bad = tmp_path / "run.toml"
    bad.write_text('variant = "srwm"\n' + body)
    with pytest.raises(ValueError, match=msg):
        load_train_config(bad)
    ok = tmp_path / "ok.toml"
    ok.write_text('variant = "srwm"\nlr = 1\nmax_minutes = 5\n[acceptance]\nmin_rank_acc = 0.6\n')
    cfg = load_train_config(ok)
    assert cfg.lr == 1.0 and isinstance(cfg.lr, float) and cfg.acceptance.min_rank_acc == 0.6
