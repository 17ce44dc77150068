"""srwm-lerobot-agreement on a hand-written eval_info.json (LeRobot's layout) and srwm-eval records written
through the shared schema: the pairing, the figures, the exit status and the refusals."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lerobot_policy_srwm.agreement import AgreementError, compare, lerobot_successes, main, srwm_successes
from srwm.records import outcomes as R


def eval_info(folder: Path, tasks: dict[int, list[int]], suite: str = "libero_object") -> Path:
    """``lerobot-eval``'s ``eval_info.json``: per task, ``metrics.successes`` in episode (= init) order."""
    folder.mkdir(parents=True, exist_ok=True)
    per_task = [{"task_group": suite, "task_id": t,
                 "metrics": {"sum_rewards": [float(x) for x in y], "max_rewards": [float(x) for x in y],
                             "successes": [bool(x) for x in y], "video_paths": []}} for t, y in tasks.items()]
    (folder / "eval_info.json").write_text(json.dumps({"per_task": per_task, "per_group": {}, "overall": {}}))
    return folder


def records(run_dir: Path, tasks: dict[int, list[int]], *, variant="srwm", rule="candidate0", seeds=(0,)) -> Path:
    recs = [R.RolloutRecord(run_id="r", checkpoint_sha256="sha", variant=variant, rule=rule, K=4, suite="libero_object",
                            task_index=t, task_name=f"task{t}", init_index=i, env_seed=e, success=bool(y), steps=100,
                            step_limit=280, generation_calls=35, call_budget=1, replans=35, hardware="cpu:test")
            for t, ys in tasks.items() for i, y in enumerate(ys) for e in seeds]
    R.write_rollouts(run_dir / "rollouts" / f"{variant}__{rule}.rollouts.parquet", recs)
    return run_dir


def test_pairs_episode_n_with_init_n_and_reports_per_task(tmp_path, capsys):
    lr = {0: [1, 0, 1, 1, 0], 1: [0, 0, 1, 1, 1]}
    sr = {0: [1, 0, 1, 0, 0], 1: [0, 1, 1, 1, 1]}  # one discordant pair each way
    a = eval_info(tmp_path / "le_a", {0: lr[0]})
    b = eval_info(tmp_path / "le_b", {1: lr[1]})
    run = records(tmp_path / "run", sr)
    records(tmp_path / "run", {0: [0] * 5, 1: [0] * 5}, variant="lewm_fm")  # another variant: not paired
    rc = main([str(a), str(b), "--records", str(run), "--variant", "srwm", "--json", str(tmp_path / "ag.json")])
    out = capsys.readouterr().out
    assert rc == 0
    assert "| libero_object/0 | 3/5 | 2/5 |" in out and "| libero_object/1 | 3/5 | 4/5 |" in out
    assert "| all | 6/10" in out and "agree" in out
    ag = json.loads((tmp_path / "ag.json").read_text())
    assert (ag["n"], ag["lerobot"], ag["srwm"], ag["n10"], ag["n01"], ag["diff_pp"]) == (10, 6, 6, 1, 1, 0.0)
    assert ag["agree"] and ag["newcombe_ci"][0] < 0 < ag["newcombe_ci"][1]


def test_disagreement_exits_1(tmp_path, capsys):
    le = eval_info(tmp_path / "le", {t: [1] * 10 for t in range(3)})
    run = records(tmp_path / "run", {t: [1, 0] + [0] * 8 for t in range(3)})
    assert main([str(le), "--records", str(run), "--variant", "srwm"]) == 1
    assert "DISAGREE" in capsys.readouterr().out
    ag = compare(lerobot_successes(le), srwm_successes([run], "srwm", "candidate0"))
    assert (ag.n10, ag.n01, round(ag.diff_pp, 6)) == (27, 0, 90.0) and not ag.agree


def test_refusals_name_what_is_wrong(tmp_path, capsys):
    run = records(tmp_path / "run", {0: [1, 0]})
    with pytest.raises(AgreementError, match="eval_info.json: not found"):
        lerobot_successes(tmp_path / "nowhere")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "eval_info.json").write_text('{"overall": {}}')
    with pytest.raises(AgreementError, match="bad/eval_info.json: not a lerobot-eval"):
        lerobot_successes(tmp_path / "bad")
    le = eval_info(tmp_path / "le", {0: [1, 0, 1]})  # init 2 was never run by srwm-eval
    assert main([str(le), "--records", str(run), "--variant", "srwm"]) == 2
    assert "1 lerobot-eval episode(s) have no srwm-eval record" in capsys.readouterr().err
    with pytest.raises(AgreementError, match="no official-init rollouts of variant 'srwm' under rule 'selector'"):
        srwm_successes([run], "srwm", "selector")
    seeds = records(tmp_path / "seeds", {0: [1, 0]}, seeds=(0, 1))
    with pytest.raises(AgreementError, match="pick one with --env-seed"):
        srwm_successes([seeds], "srwm", "candidate0")
    assert len(srwm_successes([seeds], "srwm", "candidate0", env_seed=1)) == 2
    assert main([str(le), str(le), "--records", str(run), "--variant", "srwm"]) == 2  # the same folder twice
