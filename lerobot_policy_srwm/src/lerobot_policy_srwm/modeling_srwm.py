"""``SrwmPolicy``: an srwm checkpoint with a registered decision rule, as a LeRobot policy.

The checkpoint is loaded only through ``srwm.eval.policy.load_generator`` (the evaluator's loader);
every replan makes the model calls ``srwm-eval`` makes (``srwm.eval.rollout.run_rollout``):

    observation history (``eval.observe.History``: T frames one segment apart, executed actions between,
    no-op before the first frame) -> ``eval.observe.model_inputs`` -> ``eval.rollout.ReplanModel.first``
    (encode, K candidates from the recorded noise seeds ``eval.rules.noise_seed``, score) ->
    ``eval.rules.decide`` (fixed / random / selector; full resampling and suffix repair through
    ``ReplanModel.regenerate`` within the call budget) -> ``eval.safety.SafetyLayer`` (clip to LIBERO's
    [-1, 1] action box, gripper mode, fallback) -> the first ``prefix_steps`` actions, queued.

LeRobot's pipelines around it normalise ``observation.state`` and un-normalise ``action`` with the
checkpoint's statistics (``processor_srwm``); the model normalises internally, so this class feeds
it raw values: it inverts the state normalisation and normalises the chosen actions exactly as
the post-processor will un-normalise them.

Candidate noise seeds are srwm-eval's for env seed 0: (base, task index, init index, 0, replan, k),
with the task index found from the instruction (the LIBERO task with that language) and the init
index counted as LeRobot's LIBERO env assigns init states (rollout n of a task, batch element b:
init n * B + b). Both evaluators therefore draw the same candidate streams on the same init.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lerobot.policies.pretrained import PreTrainedPolicy

from .configuration_srwm import ACTION_KEY, CAMERA_KEYS, STATE_KEY, SrwmConfig
from .processor_srwm import MIN_STD, processor_files, write_processors

log = logging.getLogger(__name__)

#: LeRobot's NormalizerProcessorStep eps: MEAN_STD normalises (x - mean) / (std + eps), un-normalises x * std + mean
NORMALIZER_EPS = 1e-8
#: LeRobot's (and srwm's) LIBERO action box
ACTION_LOW, ACTION_HIGH = -1.0, 1.0
LIBERO_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")


@functools.lru_cache(maxsize=None)
def libero_task(language: str, suite: str = "") -> tuple[str, int, int]:
    """Instruction -> (suite, task index, goal leaves) of the LIBERO task with that language
    (``suite`` first, then the benchmark suites in order). Raises when no task has it."""
    import contextlib
    import io

    from libero.libero import benchmark

    from srwm.labeling.bddl import parse_bddl
    from srwm.labeling.sim.env import task_ref

    want = " ".join(language.lower().split())
    with contextlib.redirect_stdout(io.StringIO()):
        suites = benchmark.get_benchmark_dict()
        for s in ([suite] if suite else []) + [x for x in LIBERO_SUITES if x != suite]:
            b = suites[s]()
            for i in range(b.n_tasks):
                if " ".join(b.get_task(i).language.lower().split()) == want:
                    ref = task_ref(s, i)
                    return s, i, parse_bddl(ref.bddl_path).n_leaves
    raise ValueError(f"no LIBERO task has the instruction {language!r}; set --policy.n_leaves for another task")


@dataclass
class DecisionSettings:
    """What one replan runs: the rule and srwm-eval's RolloutSettings fields."""

    rule: object  # srwm.eval.rules.Rule
    K: int
    prefix_steps: int
    flow_steps: int = 0
    noise_scale: float = 1.0
    noise_seed: int = 0
    eta: float = float("-inf")
    max_calls: int = 0
    fallback: str = "safe_stop"
    gripper: str = "continuous"
    gripper_threshold: float = 0.5
    suite: str = ""

    def rollout_settings(self):
        from srwm.eval.rollout import RolloutSettings

        return RolloutSettings(K=self.K, prefix_steps=self.prefix_steps, step_limit=1 << 30, flow_steps=self.flow_steps,
                               noise_scale=self.noise_scale, noise_seed=self.noise_seed, eta=self.eta,
                               max_calls=self.max_calls, fallback=self.fallback, gripper=self.gripper,
                               gripper_threshold=self.gripper_threshold)


def decision_settings(config: SrwmConfig) -> DecisionSettings:
    """The policy config's rule, or a registered run config's (``[decision]``, ``[protocol]``, calibration)."""
    from srwm.eval.rules import REPLAN_RULES, Rule

    c = config
    K, prefix, flow, scale, base, fallback = c.K, c.prefix_steps, c.flow_steps, c.noise_scale, c.noise_seed, c.fallback
    gripper, thr, suite = c.gripper, c.gripper_threshold, ""
    eta = float("-inf") if c.eta is None else float(c.eta)
    max_calls, best_fixed = c.max_calls, None
    if c.run_config:
        from srwm.eval.protocol import load_calibration, load_run_config
        from srwm.eval.runner import generator_settings

        rc = load_run_config(c.run_config)
        d, p = rc.decision, rc.protocol
        K, prefix, flow, scale, base, fallback = d.K, d.prefix_steps, d.flow_steps, d.noise_scale, d.noise_seed, d.fallback
        gripper, thr, suite = p.gripper, p.gripper_threshold, rc.suite
        cal = load_calibration(rc.resolve(rc.calibration), rc) if rc.calibration else None
        name = c.run_checkpoint or rc.checkpoints[0].name
        if name not in {k.name for k in rc.checkpoints}:
            raise ValueError(f"{c.run_config}: no [[checkpoints]] entry {name!r}")
        s = generator_settings(rc, cal, name)
        eta, max_calls, best_fixed = s["eta"], s["max_calls"], s["best_fixed_id"]
    if c.rule == "candidate0":
        rule = Rule("candidate0", 0)
    elif c.rule == "fixed":
        rule = Rule("candidate0", 0) if c.candidate == 0 else Rule("fixed", int(c.candidate))
    elif c.rule == "best_fixed":
        if best_fixed is None:
            raise ValueError("rule best_fixed needs a run_config with a calibration (its best fixed id)")
        rule = Rule("candidate0", 0) if best_fixed == 0 else Rule("fixed", int(best_fixed))
    else:
        rule = Rule(c.rule)
    if rule.stream is not None and not 0 <= rule.stream < K:
        raise ValueError(f"candidate stream {rule.stream} is outside 0..{K - 1}")
    return DecisionSettings(rule, K, prefix, flow, scale, base, eta if rule.name in REPLAN_RULES else float("-inf"),
                            max_calls, fallback, gripper, thr, suite)


@dataclass
class EnvState:
    """One env of the batch between resets (what ``run_rollout`` keeps as locals)."""

    language: str
    task_index: int
    init_index: int
    n_leaves: int
    history: object  # srwm.eval.observe.History
    safety: object  # srwm.eval.safety.SafetyLayer
    rng: np.random.Generator
    t: int = 0
    replan: int = 0
    need: set = field(default_factory=set)
    queue: list = field(default_factory=list)


class SrwmPolicy(PreTrainedPolicy):
    config_class = SrwmConfig
    name = "srwm"

    def __init__(self, config: SrwmConfig, generator=None, dataset_stats=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        if generator is None:  # a fresh model (lerobot-train from scratch): the config's preset, initialised
            from srwm.eval.policy import random_generator

            generator = random_generator(config.variant, (config.model_config or {}).get("name", "cpu"))
            stats = dataset_stats or (config.norm_stats or None)
            if stats:
                generator.model.set_norm_stats({k: {"mean": _list(stats[k]["mean"]), "std": _list(stats[k]["std"])}
                                                for k in (ACTION_KEY, STATE_KEY)})
            config.model_config = generator.config.to_dict()
            config.vocabulary = list(generator.vocabulary.words)
            config.norm_stats = generator.model.norm_stats()
        self.generator = generator
        self.model = generator.model  # registered submodule: .to(device), parameters(), state_dict()
        self.settings = decision_settings(config)
        self._rollouts: dict[str, int] = {}  # rollouts begun per instruction since the policy was made
        self.reset()

    # ------------------------------------------------------------------------------------ loading
    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: SrwmConfig | None = None, **kwargs) -> "SrwmPolicy":
        """A local srwm ``pretrained_model`` folder (what ``--policy.path`` names) through
        ``srwm.eval.policy.load_generator``; writes LeRobot's processor files beside its ``config.json`` when
        they are missing (``processor_srwm.write_processors``), as ``make_pre_post_processors`` reads them next."""
        from lerobot.configs.policies import PreTrainedConfig

        from srwm.eval.policy import load_generator

        path = Path(pretrained_name_or_path)
        if not path.is_dir():
            raise FileNotFoundError(f"{path}: not a local srwm checkpoint folder (this plugin loads nothing from a hub)")
        if config is None:
            config = PreTrainedConfig.from_pretrained(path)
        if not isinstance(config, SrwmConfig):
            raise ValueError(f"{path}: a {config.type!r} config, not srwm")
        gen = load_generator(str(path), device="cpu")
        policy = cls(config, generator=gen)
        pdir = Path(gen.info.get("path") or path)
        if (pdir / "config.json").is_file() and not all(f.is_file() for f in processor_files(pdir)):
            written = write_processors(pdir, config)
            log.info("wrote LeRobot's processor files for %s: %s", pdir, ", ".join(f.name for f in written))
        policy.to(config.device or "cpu")
        policy.eval()
        return policy

    def _save_pretrained(self, save_directory: Path, state_dict=None) -> None:
        """config.json (srwm's keys + LeRobot's) and model.safetensors in srwm's format, so both
        ``lerobot-eval`` and srwm's own loader read the result."""
        from safetensors.torch import save_file

        c = self.config
        c.model_config = self.generator.config.to_dict()
        c.vocabulary = list(self.generator.vocabulary.words)
        c.variant = self.generator.variant
        if not c.norm_stats:
            c.norm_stats = self.model.norm_stats()
        c._save_pretrained(save_directory)
        sd = state_dict or self.model.state_dict()
        sd = {k.removeprefix("model."): v.detach().float().cpu().contiguous() if v.is_floating_point() else v.detach().cpu().contiguous()
              for k, v in sd.items()}
        save_file(sd, str(Path(save_directory) / "model.safetensors"), metadata={"format": "pt", "srwm": c.format})

    # ------------------------------------------------------------------------------------ LeRobot API
    def get_optim_params(self) -> list[dict]:
        return [{"params": [p for p in self.model.parameters() if p.requires_grad]}]

    def reset(self) -> None:
        """A new rollout: every env's history, queue, replan count and safety layer start over."""
        self._envs: list[EnvState] | None = None

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """(B, 7) normalised actions: the queued prefix of each env's last decision, replanning when it is spent."""
        envs = self._observe(batch)
        if not envs[0].queue:
            self._decide(envs)
        out = []
        for e in envs:
            a = e.queue.pop(0)
            e.safety.executed(a)
            e.history.add_action(e.t, a)
            e.t += 1
            out.append(a)
        return self._normalise_actions(np.stack(out))

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """(B, prefix_steps, 7) normalised: a fresh decision from the current observation (queued chunks
        are replaced; ``select_action`` executes them one by one)."""
        envs = self._observe(batch)
        self._decide(envs)
        return torch.stack([self._normalise_actions(np.stack(e.queue)) for e in envs])

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """Flow-matching loss of the action head (the paper's L_FM, srwm.model.losses.flow_matching_loss) on a
        LeRobot batch: ``observation.*`` one frame (the history repeats it, no-op past actions: what the
        evaluator's first replan sees), ``action`` (B, H, 7) normalised, ``task`` the instructions. Fine-tunes
        the generator on any LeRobot dataset with srwm's keys; the full SR-WM objective (negatives, semantic
        labels, future frames) is srwm-train's."""
        from srwm.model.losses import flow_matching_loss

        images, state = self._frames(batch)
        langs = list(batch["task"]) if "task" in batch else [""] * len(state)
        inputs = self._inputs(images, state, langs, [self._task(s)[2] for s in langs])
        enc = self.model.encode(inputs)
        a1 = batch[ACTION_KEY].to(enc.cond.dtype)
        a1 = self._renormalise_actions(a1)  # pipeline-normalised -> the model's normalised units (equal stats: identity)
        b = a1.shape[0]
        tau = torch.rand(b, device=a1.device, dtype=a1.dtype)
        eps = torch.randn_like(a1)
        a_tau = tau[:, None, None] * a1 + (1 - tau[:, None, None]) * eps
        v = self.model.fm_head(a_tau, tau, enc.cond, enc.cond_mask, None)
        mask = ~batch["action_is_pad"].bool() if "action_is_pad" in batch else None
        loss = flow_matching_loss(v, a1 - eps, mask)
        return loss, {"fm_loss": float(loss.detach())}

    # ------------------------------------------------------------------------------------ internals
    def _task(self, language: str) -> tuple[str, int, int]:
        if self.config.n_leaves:
            try:
                s, i, _ = libero_task(language, self.settings.suite)
            except ValueError:
                s, i = "", -1
            return s, i, int(self.config.n_leaves)
        return libero_task(language, self.settings.suite)

    def _frames(self, batch) -> tuple[np.ndarray, np.ndarray]:
        """-> images (B, V, H, W, 3) uint8 in the dataset's orientation, raw state (B, 8) float32."""
        views = []
        for k in CAMERA_KEYS:
            x = batch[k]
            if x.dim() == 5:  # (B, n_obs_steps, 3, H, W): the current frame
                x = x[:, -1]
            views.append((x.float() * 255.0).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy())
        s = batch[STATE_KEY].float()
        if s.dim() == 3:
            s = s[:, -1]
        mean, std = self.model.state_mean.to(s.device), self.model.state_std.to(s.device)
        raw = s * (std + NORMALIZER_EPS) + mean  # inverse of the pre-processor's (x - mean) / (std + eps)
        return np.stack(views, 1), raw.cpu().numpy().astype(np.float32)

    def _inputs(self, images: np.ndarray, state: np.ndarray, langs: list[str], n_leaves: list[int]):
        """B samples of one frame each -> ModelInputs (B, T, ...) as the evaluator's first replan builds them."""
        from srwm.eval.observe import History, Observation, model_inputs

        cfg = self.generator.config
        rows = []
        for i in range(len(state)):
            h = History(cfg.history, cfg.segment_len)
            h.add_obs(Observation(0, images[i], state[i]))
            window, past = h.window(0)
            rows.append(model_inputs(window, past, langs[i], self.generator.vocabulary, cfg, n_leaves[i]))
        first = rows[0]
        cat = {f.name: torch.cat([getattr(r, f.name) for r in rows]) for f in dataclasses.fields(first)
               if isinstance(getattr(first, f.name), torch.Tensor)}
        return dataclasses.replace(first, **cat).to(self._device())

    def _device(self) -> torch.device:
        return self.model.action_mean.device

    def _observe(self, batch) -> list[EnvState]:
        """Start the envs' state on a rollout's first call; add the current frame where a replan will read it."""
        from srwm.eval.observe import History, Observation
        from srwm.eval.rules import rule_rng
        from srwm.eval.safety import SafetyLayer

        images, state = self._frames(batch)
        b = len(state)
        if self._envs is None:
            langs = list(batch.get("task") or [""] * b)
            st, cfg, envs = self.settings, self.generator.config, []
            for i, lang in enumerate(langs):
                _, task, n_leaves = self._task(lang)
                n = self._rollouts.get(lang, 0)
                init = n * b + i  # LeRobot's LiberoEnv: init_state_id = episode_index + rollouts * n_envs
                rule = st.rule
                rng = rule_rng(st.noise_seed, task, init, 0, rule.name if rule.stream is None else f"fixed{rule.stream}")
                safety = SafetyLayer(np.full(7, ACTION_LOW), np.full(7, ACTION_HIGH), st.fallback, gripper=st.gripper,
                                     gripper_threshold=st.gripper_threshold)
                envs.append(EnvState(lang, task, init, n_leaves, History(cfg.history, cfg.segment_len), safety, rng, need={0}))
            for lang in set(langs):
                self._rollouts[lang] = self._rollouts.get(lang, 0) + 1
            self._envs = envs
        if len(self._envs) != b:
            raise ValueError(f"batch of {b} envs, the rollout began with {len(self._envs)}")
        for i, e in enumerate(self._envs):
            if e.t in e.need and e.t not in e.history.obs:
                e.history.add_obs(Observation(e.t, images[i], state[i]))
        return self._envs

    def _decide(self, envs: list[EnvState]) -> None:
        """One replan per env, as ``srwm.eval.rollout.run_rollout`` makes it: its queue becomes the chosen
        chunk's first ``prefix_steps`` actions after the safety layer."""
        from srwm.eval.observe import model_inputs
        from srwm.eval.rollout import ReplanModel
        from srwm.eval.rules import Candidate, decide, first_pass, noise_seed

        st, cfg = self.settings, self.generator.config
        rm = ReplanModel(self.generator, st.rollout_settings())
        J, n = cfg.num_segments, min(st.prefix_steps, cfg.chunk_len)
        max_calls = st.max_calls or st.K
        for e in envs:
            window, past = e.history.window(e.t)
            inputs = model_inputs(window, past, e.language, self.generator.vocabulary, cfg, e.n_leaves).to(self._device())
            ks = first_pass(st.rule, st.K, e.rng)
            seed = functools.partial(noise_seed, st.noise_seed, e.task_index, e.init_index, 0, e.replan)
            enc, cands, sel, heads = rm.first(inputs, [seed(k) for k in ks])
            first = [Candidate(("first", i), float(sel.scores[0, i]), int(sel.violation_segment[0, i]), f"k{k}")
                     for i, k in enumerate(ks)]
            store = {("first", i): cands[0, i] for i in range(len(ks))}

            def regen(kind, anchor, jstar, i, enc=enc, store=store, seed=seed):
                chunk, s2, _ = rm.regenerate(enc, kind, store[anchor.handle], jstar, seed(st.K + i))
                store[(kind, i)] = chunk
                return Candidate((kind, i), float(s2.scores[0, 0]), int(s2.violation_segment[0, 0]),
                                 ("resample" if kind == "full" else "repair") + str(i))

            dec = decide(st.rule, first, J, st.eta, max(max_calls, len(ks)), regen)
            if dec.chosen is None:
                prior = cands[0, 0].cpu().numpy() if 0 in ks else None
                chunk = e.safety.on_rejected(e.t, n, prior)
            else:
                chunk = e.safety.filter(store[dec.chosen.handle].cpu().numpy()[:n], e.t)
            e.queue = list(chunk)
            e.need = set(e.history.needed_steps(e.t + n))
            e.replan += 1

    def _normalise_actions(self, a: np.ndarray) -> Tensor:
        """Raw (..., 7) -> what the post-processor un-normalises back to them (x * std + mean)."""
        t = torch.as_tensor(np.asarray(a), dtype=torch.float32, device=self._device())
        return (t - self.model.action_mean) / self.model.action_std

    def _renormalise_actions(self, a: Tensor) -> Tensor:
        """Pipeline-normalised (x - mean) / (std + eps) -> the model's (x - mean) / std (same stats)."""
        std = self.model.action_std.to(a.dtype)
        return a * (std + NORMALIZER_EPS) / std


def _list(x) -> list[float]:
    return torch.as_tensor(np.asarray(x.cpu() if isinstance(x, Tensor) else x, dtype=np.float32)).flatten().tolist()


__all__ = ["SrwmPolicy", "libero_task", "decision_settings", "DecisionSettings", "MIN_STD"]
