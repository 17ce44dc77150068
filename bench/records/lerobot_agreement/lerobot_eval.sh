#!/bin/bash
# Issue 25 item 3: lerobot-eval on the committed SR-WM checkpoint (step 22,500) on libero_object
# tasks 0-9 x official test inits 0-9 (n_episodes=10 per task), the registered run's decision
# settings (--policy.run_config). Code at 2c58389 (worktree /work/wt-le). Two processes: tasks 0-4, 5-9.
# usage: lerobot_eval.sh NAME RULE [extra lerobot-eval flags]
NAME=$1; RULE=$2; shift 2; EXTRA="$@"
cd /work/wt-le
export PYTHONPATH=/work/wt-le:/work/wt-le/lerobot_policy_srwm/src MUJOCO_GL=egl HF_HUB_OFFLINE=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
OUT=/work/evals/lerobot_eval/$NAME
mkdir -p $OUT
run() { # $1 = name, $2 = task id list
  [ -f $OUT/$1/eval_info.json ] && { echo "$1 done"; return; }
  rm -rf $OUT/$1
  /usr/bin/time -v /work/main/.venv/bin/lerobot-eval --policy.path=/work/lerobot_ckpt/srwm_022500 \
    --policy.run_config=data_manifests/runs/libero_object50_test.toml --policy.run_checkpoint=srwm --policy.rule=$RULE \
    --env.type=libero --env.task=libero_object --env.task_ids="$2" --eval.n_episodes=10 --eval.batch_size=1 \
    --env.episode_length=280 --env.observation_height=64 --env.observation_width=64 --policy.device=cpu \
    $EXTRA --output_dir=$OUT/$1 > $OUT/$1.log 2>&1
  echo "$1 rc=$?"
}
run a '[0,1,2,3,4]' &
run b '[5,6,7,8,9]' &
wait
