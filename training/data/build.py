"""`dual-aeb data build`: episodes -> decision moments -> labelled, balanced QA samples.

    episodes (draw_episode) --run, fork--> candidates per episode --quotas--> samples
      --50 % wrong prompts, QA text--> DIR/train.json, DIR/test.json, DIR/frames/,
      DIR/manifest.json, DIR/DATASHEET.md

Workers run whole episodes (`run_episode`): the episode at 10 Hz under its policy, a
candidate moment every `stride_ticks` (a phase drawn per episode), each labelled from its
counterfactual future (`labels`), at most `PER_EPISODE` moments per class kept, their frame
windows rendered to PNG. The main process takes episodes in index order and fills the class
quotas (1:1:1), so the result depends on the seed, never on the worker count. Then exactly
half of the samples get a prompt whose decision differs from the label, the rule AEB's own
mistakes counted: the rest of that half is written by the prompt writer on a wrong action.
"""

from __future__ import annotations

import copy
import json
import math
import random
import shutil
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import proto
from services.rule_aeb.prompt import aeb_prompt
from sim.runner import RunnerConfig

from . import qa
from .describe import describe
from .episodes import EpisodeSpec, build_setup, draw_episode
from .labels import EMERGENCY_S, WARNING_S, label_for
from .rollout import Episode, Tick
from .schema import Sample, SampleMeta, brake_target, dump_samples, sample_id

__all__ = ["GENERATOR_VERSION", "BuildConfig", "Candidate", "build", "run_episode"]

GENERATOR_VERSION = "sim-data-1"
CLASSES = (proto.Action.EMERGENCY_BRAKING, proto.Action.EARLY_WARNING, proto.Action.NORMAL)
PER_EPISODE = {proto.Action.EMERGENCY_BRAKING: 5, proto.Action.EARLY_WARNING: 5,
               proto.Action.NORMAL: 4}
WRONG_SHARE = 0.5  # the paper: half the training prompts carry a wrong initial decision
RULE_HORIZON = 3.0  # [s] the rule AEB's horizon, as its prompts state it
PNG_LEVEL = 1  # zlib level: flat-shaded frames stay small, and encode three times faster


@dataclass(frozen=True)
class BuildConfig:
    out: Path
    samples: int = 10_000
    seed: int = 0
    frames: int = 5  # per window
    frame_size: int = 384  # [px] square, as the closed loop renders
    frame_spacing_s: float = 0.4  # [s] between a window's frames: 5 frames span 1.6 s
    stride_ticks: int = 2  # decision ticks between candidate moments
    test_share: float = 0.1  # of episodes
    workers: int = 1
    round_size: int = 32  # episodes per round (fixed, so results do not depend on workers)
    max_episodes: int | None = None  # give up after this many (default 10 x samples)


@dataclass
class Candidate:
    """One labelled moment, everything the main process needs to write its sample."""

    episode: str
    family: str
    policy: str
    k: int
    t: float
    label: proto.Action
    contact_time: float | None
    scene: proto.Scene
    rule: proto.RuleDecision
    steer: float
    objects: list[qa.CriticalObject]
    answer_object: qa.CriticalObject | None
    hidden: bool
    phantom: str | None  # the advert perception took for a person ("face", "poster")
    attributes: qa.SceneAttributes
    frames: list[str]  # relative to the output folder
    test: bool
    extra: dict = field(default_factory=dict)


DECISION_HZ = RunnerConfig().decision_hz  # [Hz] the episodes' decision rate


def spacing_ticks(cfg: BuildConfig) -> int:
    """Decision ticks between a window's frames."""
    return max(1, int(round(cfg.frame_spacing_s * DECISION_HZ)))


# --- worker side ------------------------------------------------------------------------
def run_episode(args: tuple[BuildConfig, int, frozenset[proto.Action]]
                ) -> tuple[int, list[Candidate]]:
    """Run episode `index`, label its candidate moments, render the windows of those kept
    (at most PER_EPISODE a class; none of the classes in `full`)."""
    cfg, index, full = args
    spec = draw_episode(cfg.seed, index)
    if not spec.hazard and proto.Action.NORMAL in full:
        return index, []  # a hazard-free drive has nothing else to give
    setup = build_setup(spec)
    episode = Episode(spec.scenario, setup, spec.policy)
    hz = episode.config.decision_hz
    spacing = spacing_ticks(cfg)
    first = spacing * (cfg.frames - 1)
    rng = np.random.default_rng((cfg.seed, index, 3))
    phase = int(rng.integers(0, cfg.stride_ticks))
    saved: dict[int, Episode | None] = {}
    ticks: list[Tick] = []
    # the AD stack alone needs no fork (its own future is the counterfactual) except where
    # the time limit may cut that future short
    late = setup.time_limit - WARNING_S - 0.5
    while not episode.over:
        k = episode.k
        candidate = k >= first and (k - phase) % cfg.stride_ticks == 0
        if candidate:
            if spec.policy == "rule" or k / hz >= late:
                saved[k] = copy.deepcopy(episode)
            else:
                saved[k] = None
        ticks.append(episode.tick(record=candidate))
    horizon_ticks = int(math.ceil(WARNING_S * hz))
    hit = episode.world.collision
    labelled: dict[proto.Action, list[tuple[int, float | None, str | None]]] = {
        c: [] for c in CLASSES}
    for k, start in saved.items():
        window = ticks[k:k + horizon_ticks + 1]
        own = len(window) > horizon_ticks or hit is not None
        if start is None or (own and not any(t.intervened for t in window)):
            ahead = ((round(hit.t - ticks[k].t, 6), hit.actor_id)
                     if hit is not None and hit.t - ticks[k].t <= WARNING_S + 1e-9 else None)
        else:
            ahead = start.contact_ahead(WARNING_S)
        contact, contact_id = ahead if ahead else (None, None)
        labelled[label_for(contact)].append((k, contact, contact_id))
    test = bool(np.random.default_rng((cfg.seed, index, 2)).random() < cfg.test_share)
    from sim.render import FrontCamera
    camera = FrontCamera(cfg.frame_size, cfg.frame_size, environment=spec.environment,
                         seed=spec.scenario.rng_seed)
    out: list[Candidate] = []
    for action in CLASSES:
        options = [] if action in full else labelled[action]
        if len(options) > PER_EPISODE[action]:  # a run of consecutive moments: shared frames
            begin = int(rng.integers(0, len(options) - PER_EPISODE[action] + 1))
            options = options[begin:begin + PER_EPISODE[action]]
        for k, contact, contact_id in options:
            out.append(_candidate(cfg, spec, setup, camera, ticks, k, spacing, action, contact,
                                  contact_id, test))
    out.sort(key=lambda c: c.k)
    return index, out


def _candidate(cfg: BuildConfig, spec: EpisodeSpec, setup, camera, ticks: list[Tick], k: int,
               spacing: int, label: proto.Action, contact: float | None,
               contact_id: str | None, test: bool) -> Candidate:
    tick = ticks[k]
    described = describe(tick.snap, camera, contact_id)
    answer_obj, hidden, phantom = None, False, None
    if label is not proto.Action.NORMAL and contact_id is not None:
        if contact_id in described.ids:
            answer_obj = described.by_id[contact_id]
        elif described.hidden_by is not None:
            answer_obj, hidden = described.by_id[described.hidden_by], True
        else:  # out of the camera's view: named without a box
            answer_obj = described.by_id.get(contact_id)
    elif label is proto.Action.NORMAL:
        adverts = {a.id: a.advert for a in tick.snap.actors if a.advert}
        carriers = [i for i in described.ids if i in adverts]
        fake = any(d.false_positive for d in tick.seen)
        if carriers and fake:
            answer_obj, phantom = described.by_id[carriers[0]], adverts[carriers[0]]
        elif described.objects:
            answer_obj = described.objects[0]
    frames = []
    folder = cfg.out / "frames" / spec.id
    folder.mkdir(parents=True, exist_ok=True)
    for j in range(k - spacing * (cfg.frames - 1), k + 1, spacing):
        path = folder / f"{j:04d}.png"
        if not path.exists():
            camera.render_image(setup.road, ticks[j].snap).save(path, format="PNG",
                                                                compress_level=PNG_LEVEL)
        frames.append(f"frames/{spec.id}/{j:04d}.png")
    env = spec.environment
    road = "intersection" if setup.road.intersection is not None else "arterials"
    return Candidate(spec.id, spec.family, spec.policy, k, round(tick.t, 3), label, contact,
                     tick.scene, tick.rule, round(tick.plan.steer, 4), described.objects,
                     answer_obj, hidden, phantom,
                     qa.SceneAttributes(env.weather, env.light, env.scene, road), frames, test,
                     {"gt_actor": contact_id, "ego_speed": round(tick.snap.ego.speed, 3)})


# --- main side ----------------------------------------------------------------------------
def _quotas(n: int) -> dict[proto.Action, int]:
    base = {c: n // 3 for c in CLASSES}
    for c in CLASSES[: n - 3 * (n // 3)]:
        base[c] += 1
    return base


def _collect(cfg: BuildConfig, progress: bool) -> tuple[list[Candidate], int]:
    """Candidates in episode order until every class quota is full."""
    from tqdm import tqdm

    quotas = _quotas(cfg.samples)
    taken: list[Candidate] = []
    counts: Counter = Counter()
    limit = cfg.max_episodes or 10 * cfg.samples + 100
    bar = tqdm(total=cfg.samples, desc="samples", unit="sample", disable=not progress,
               file=sys.stderr)
    next_index, used = 0, 0
    pool = None
    if cfg.workers > 1:
        import multiprocessing as mp
        pool = mp.get_context("fork").Pool(cfg.workers)
    try:
        while any(counts[c] < quotas[c] for c in CLASSES):
            if next_index >= limit:
                raise RuntimeError(f"{limit} episodes did not fill the quotas {dict(counts)}")
            full = frozenset(c for c in CLASSES if counts[c] >= quotas[c])
            jobs = [(cfg, i, full)
                    for i in range(next_index, min(limit, next_index + cfg.round_size))]
            next_index += len(jobs)
            results = (pool.imap(run_episode, jobs, chunksize=2) if pool
                       else map(run_episode, jobs))
            for index, cands in results:
                if all(counts[c] >= quotas[c] for c in CLASSES):
                    break
                used = index + 1
                for cand in cands:
                    if counts[cand.label] < quotas[cand.label]:
                        counts[cand.label] += 1
                        taken.append(cand)
                        bar.update(1)
                bar.set_postfix({c.value[:9]: counts[c] for c in CLASSES})
    finally:
        if pool is not None:
            pool.terminate()
        bar.close()
    return taken, used


def _wrong_action(right: proto.Action, rng: random.Random) -> proto.Action:
    return rng.choice([a for a in CLASSES if a is not right])


def _prompt_for(action: proto.Action, cand: Candidate, rng: random.Random) -> str:
    """The prompt writer's sentence for `action` on this moment's perceived scene, as the
    rule AEB could have written it: for normal, nothing expected; for a brake or a warning,
    the rule's critical agent (or else the nearest perceived agent ahead) at a time inside
    the action's band (emergency within 2.0 s, warning within 2.0-3.0 s)."""
    rule, scene = cand.rule, cand.scene
    if action is proto.Action(rule.action):
        return rule.aeb_prompt
    if action is proto.Action.NORMAL:
        return aeb_prompt(action, proto.Reason(rule="none"), scene.ego, None, RULE_HORIZON)
    agents = {a.id: a for a in scene.agents}
    agent = agents.get(rule.critical_agent_id) if rule.critical_agent_id else None
    if agent is None:
        ahead = sorted((a for a in scene.agents if a.x > 0),
                       key=lambda a: math.hypot(a.x, a.y))
        agent = ahead[0] if ahead else None
    when = (rng.uniform(0.4, EMERGENCY_S) if action is proto.Action.EMERGENCY_BRAKING
            else rng.uniform(EMERGENCY_S + 0.05, WARNING_S))
    reason = proto.Reason(rule="ttc", agent_id=agent.id if agent else None,
                          step_time=round(max(0.0, when - 0.5), 1),
                          infraction_time=round(when, 2), ttc=0.5)
    return aeb_prompt(action, reason, scene.ego, agent, RULE_HORIZON)


def _prompts(cands: list[Candidate], seed: int) -> list[tuple[proto.Action, str]]:
    """(prompt action, AEB-Prompt) per candidate: within each (split, label) group exactly
    WRONG_SHARE of the prompts are wrong (rounded), so neither split nor label tells from the
    prompt alone whether to trust it."""
    actions = [proto.Action(c.rule.action) for c in cands]
    groups: dict[tuple[bool, proto.Action], list[int]] = {}
    for i, c in enumerate(cands):
        groups.setdefault((c.test, c.label), []).append(i)
    for (test, label), members in sorted(groups.items(), key=lambda g: (g[0][0], g[0][1].value)):
        rng = random.Random(f"{seed}-prompts-{test}-{label.value}")
        wrong = [i for i in members if actions[i] is not label]
        right = [i for i in members if actions[i] is label]
        target = round(WRONG_SHARE * len(members))
        if len(wrong) < target:
            for i in rng.sample(right, target - len(wrong)):
                actions[i] = _wrong_action(label, rng)
        else:
            for i in rng.sample(wrong, len(wrong) - target):
                actions[i] = label
    return [(a, _prompt_for(a, c, random.Random(f"{seed}-{c.episode}-{c.k}-p")))
            for a, c in zip(actions, cands, strict=True)]


def _sample(cand: Candidate, prompt_action: proto.Action, prompt: str, seed: int) -> Sample:
    rng = random.Random(f"{seed}-{cand.episode}-{cand.k}")
    turns = qa.conversation(
        qa.scenario_question(rng), qa.scenario_answer(cand.attributes, rng),
        qa.objects_question(rng), qa.objects_answer(cand.objects, rng),
        qa.decision_question(prompt, rng),
        qa.decision_answer(cand.label, rng, obj=cand.answer_object,
                           contact_time=cand.contact_time, phantom=cand.phantom,
                           hidden=cand.hidden))
    a = cand.attributes
    meta = SampleMeta(source="sim", family=cand.family, weather=a.weather, light=a.light,
                      scene=a.scene, road=a.road, t=cand.t, contact_time=cand.contact_time,
                      prompt_action=prompt_action, prompt_wrong=prompt_action is not cand.label,
                      aeb_prompt=prompt, policy=cand.policy, phantom=cand.phantom,
                      hidden=cand.hidden,
                      **cand.extra)
    return Sample(id=sample_id(seed, cand.episode, cand.k), video=cand.frames,
                  conversations=turns, action=(cand.steer, brake_target(cand.label)),
                  label=cand.label, rule_action=proto.Action(cand.rule.action),
                  episode=cand.episode, meta=meta)


def build(cfg: BuildConfig, progress: bool = True) -> dict:
    """Build the data set into `cfg.out`; returns the manifest."""
    start = time.perf_counter()
    if (cfg.out / "frames").exists():
        shutil.rmtree(cfg.out / "frames")
    cfg.out.mkdir(parents=True, exist_ok=True)
    cands, episodes = _collect(cfg, progress)
    prompts = _prompts(cands, cfg.seed)
    samples = [_sample(c, a, p, cfg.seed) for c, (a, p) in zip(cands, prompts, strict=True)]
    train = [s for s, c in zip(samples, cands, strict=True) if not c.test]
    test = [s for s, c in zip(samples, cands, strict=True) if c.test]
    dump_samples(train, cfg.out / "train.json")
    dump_samples(test, cfg.out / "test.json")
    _prune_frames(cfg.out, samples)
    manifest = _manifest(cfg, samples, train, test, episodes, time.perf_counter() - start)
    (cfg.out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    (cfg.out / "DATASHEET.md").write_text(datasheet(manifest))
    return manifest


def _prune_frames(out: Path, samples: list[Sample]) -> None:
    """Delete frames no sample refers to (windows of moments beyond the quotas)."""
    used = {p for s in samples for p in s.video}
    for path in (out / "frames").glob("*/*.png"):
        if f"frames/{path.parent.name}/{path.name}" not in used:
            path.unlink()
    for folder in (out / "frames").iterdir():
        if folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()


def _counts(samples: list[Sample], key) -> dict[str, int]:
    return dict(sorted(Counter(key(s) for s in samples).items()))


def _manifest(cfg: BuildConfig, samples, train, test, episodes: int, seconds: float) -> dict:
    def split(items: list[Sample]) -> dict:
        return {"samples": len(items), "episodes": len({s.episode for s in items}),
                "by_class": _counts(items, lambda s: s.label.value),
                "wrong_prompt_share": round(sum(bool(s.meta.prompt_wrong) for s in items)
                                            / max(1, len(items)), 4)}
    return {
        "generator": GENERATOR_VERSION, "seed": cfg.seed, "samples": len(samples),
        "frames_per_window": cfg.frames, "frame_size": cfg.frame_size,
        "frame_spacing_s": spacing_ticks(cfg) / DECISION_HZ, "episodes_run": episodes,
        "test_share": cfg.test_share,
        "labels": {"emergency_braking": f"contact within {EMERGENCY_S} s",
                   "early_warning": f"contact within {WARNING_S} s",
                   "normal": f"no contact within {WARNING_S} s",
                   "counterfactual": "the AD stack alone (no AEB) from the moment on"},
        "train": split(train), "test": split(test),
        "by_class": _counts(samples, lambda s: s.label.value),
        "by_family": _counts(samples, lambda s: s.meta.family),
        "by_weather": _counts(samples, lambda s: s.meta.weather),
        "by_light": _counts(samples, lambda s: s.meta.light),
        "by_scene": _counts(samples, lambda s: s.meta.scene),
        "by_road": _counts(samples, lambda s: s.meta.road),
        "wrong_prompt_share": round(sum(bool(s.meta.prompt_wrong) for s in samples)
                                    / max(1, len(samples)), 4),
        "rule_agrees_with_label": round(sum(s.rule_action is s.label for s in samples)
                                        / max(1, len(samples)), 4),
        "workers": cfg.workers, "build_seconds": round(seconds, 1),
    }


def datasheet(manifest: dict) -> str:
    """A short datasheet for the build (motivation, composition, collection, labels, use)."""
    lines = [
        "# Datasheet: Dual-AEB simulator training data", "",
        f"Generator `{manifest['generator']}`, seed {manifest['seed']}, "
        f"{manifest['samples']} samples from {manifest['episodes_run']} episodes "
        f"({manifest['build_seconds']} s on {manifest['workers']} worker(s)).", "",
        "**Motivation.** Training and open-loop evaluation of the MLLM-powered AEB (the paper's "
        "three QA rounds plus a braking target) without the paper's unreleased data.", "",
        "**Composition.** Each sample: a window of "
        f"{manifest['frames_per_window']} front-camera frames ({manifest['frame_size']} px, "
        f"{manifest['frame_spacing_s']} s apart, PNG), six conversation turns (scenario, "
        "critical objects with 2-D boxes, decision prefixed with the rule AEB's AEB-Prompt), "
        "`action` = [steer, brake target], `label`, `rule_action`, `episode`, `meta`.", "",
        "| split | samples | episodes | by class | wrong prompts |", "|---|---|---|---|---|"]
    for name in ("train", "test"):
        s = manifest[name]
        lines.append(f"| {name} | {s['samples']} | {s['episodes']} | {s['by_class']} | "
                     f"{s['wrong_prompt_share']} |")
    lines += [
        "", f"Families: {manifest['by_family']}", "",
        f"Weather: {manifest['by_weather']}; light: {manifest['by_light']}; "
        f"scene: {manifest['by_scene']}; road: {manifest['by_road']}.", "",
        "**Labels.** From the simulator's ground truth, counterfactually: "
        f"{manifest['labels']['counterfactual']}; emergency braking = "
        f"{manifest['labels']['emergency_braking']}, early warning = "
        f"{manifest['labels']['early_warning']}, else normal. Not from the rule AEB: it "
        f"agrees with the label on {manifest['rule_agrees_with_label']:.1%} of the samples.",
        "", f"**Split.** By episode, {manifest['test_share']:.0%} of the episodes to test: no "
        "episode has windows on both sides.", "",
        "**Limits.** A flat-shaded simulator world: straight four-lane roads with or without "
        "one intersection, box-shaped road users, scripted behaviours. A model trained on it "
        "knows this world, nothing else.", ""]
    return "\n".join(lines)
