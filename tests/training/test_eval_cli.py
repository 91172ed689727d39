"""`dual-aeb eval` end to end: the predictions form on a hand-written data file, the `--model`
form on the embedded tiny model, the baselines, and bad input (exit code 2, no traceback)."""

from __future__ import annotations

import json
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cli.main import main
from proto import Action, Mode
from training.data import qa
from training.data.schema import Sample, SampleMeta, sample_id

EB, EW, N = Action.EMERGENCY_BRAKING, Action.EARLY_WARNING, Action.NORMAL


def make_samples(labels: list[Action], rule_actions: list[Action | None], *,
                 frames: int = 2, tag: str = "test") -> list[Sample]:
    """Samples whose answers come from the QA templates; frames `frames/<tag><i>/<f>.png`."""
    rng = random.Random(len(labels))
    attrs = qa.SceneAttributes("rainy", "night", "urban", "intersection")
    car = qa.CriticalObject("car", "ahead", "is stopped", color="red", box=(10, 12, 30, 28))
    out = []
    for i, (label, rule) in enumerate(zip(labels, rule_actions, strict=True)):
        prompt = f"Initial decision: {rule.value if rule else 'none'}."
        turns = qa.conversation(
            qa.scenario_question(rng), qa.scenario_answer(attrs, rng),
            qa.objects_question(rng), qa.objects_answer([car], rng),
            qa.decision_question(prompt, rng),
            qa.decision_answer(label, rng, obj=car, contact_time=1.2))
        out.append(Sample(id=sample_id(tag, i), video=[f"frames/{tag}{i}/{f}.png"
                                                       for f in range(frames)],
                          conversations=turns, action=(0.0, 1.0 if label is EB else 0.0),
                          label=label, rule_action=rule, episode=f"{tag}{i}",
                          meta=SampleMeta(source="sim", aeb_prompt=prompt)))
    return out


def write_data(path: Path, samples: list[Sample], *, with_frames: bool = False,
               size: int = 24) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps([s.model_dump(mode="json", by_alias=True) for s in samples]))
    if with_frames:
        for k, s in enumerate(samples):
            for f, rel in enumerate(s.video):
                rng = np.random.default_rng(100 * k + f)
                (path.parent / rel).parent.mkdir(parents=True, exist_ok=True)
                Image.fromarray(rng.integers(0, 256, (size, size, 3), dtype=np.uint8)).save(
                    path.parent / rel)
    return path


def eval_cli(*args: str | Path) -> int:
    return main(["eval", *map(str, args)])


@pytest.fixture
def hand_case(tmp_path: Path):
    """4 samples (frames absent) and predictions with hand-countable outcomes."""
    samples = make_samples([EB, EB, N, EW], [EB, N, None, EW])
    data = write_data(tmp_path / "data" / "test.json", samples)
    s0 = samples[0]
    preds = [
        {"id": s0.id, "answers": s0.answers, "brake_probability": 0.9},  # exact answers, TP
        {"id": samples[1].id, "answers": {"decision": "Normal. Keep driving. <AEB>"},
         "brake_probability": 0.3},  # FN
        {"id": samples[2].id, "answers": {"decision": "Emergency braking. <AEB>"},
         "brake_probability": 0.7},  # FP
        {"id": samples[3].id, "brake_probability": 0.2},  # TN, no answers
    ]
    pred_path = tmp_path / "preds.json"
    pred_path.write_text(json.dumps(preds))
    return samples, data, pred_path


def test_the_parser_builds_without_torch_nltk_or_matplotlib() -> None:
    code = ("import sys, cli.main; p = cli.main.build_parser(); "
            "p.parse_args(['eval', '--predictions', 'p.json', '--data', 'd', '--out', 'o']); "
            "print(sorted(m for m in ('torch', 'nltk', 'matplotlib', 'rouge_score') "
            "if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


def test_predictions_form_end_to_end(hand_case, tmp_path: Path, capsys) -> None:
    samples, data, pred_path = hand_case
    out = tmp_path / "out"
    assert eval_cli("--predictions", pred_path, "--data", data, "--out", out,
                    "--no-progress") == 0
    report = json.loads((out / "report.json").read_text())
    assert report["n"] == 4 and report["method"] == "preds"
    b = report["braking"]
    assert (b["tp"], b["fp"], b["fn"], b["tn"]) == (1, 1, 1, 1)
    assert b["precision"] == 0.5 and b["recall"] == 0.5
    assert b["confusion"]["emergency_braking"] == {
        "normal": 1, "early_warning": 0, "emergency_braking": 1, "unparsed": 0}
    assert b["confusion"]["normal"]["emergency_braking"] == 1
    assert sum(b["confusion"]["early_warning"].values()) == 0  # sample 3 has no decision
    # the exact answers of sample 0 are the only scenario / objects answers
    assert report["text"]["scenario"]["n"] == 1 and report["text"]["scenario"]["bleu4"] == 1.0
    assert report["text"]["objects"]["rougeL"] == pytest.approx(1.0)
    assert report["text"]["decision"]["n"] == 3
    assert set(report["text"]["decision"]) == {"bleu4", "meteor", "rougeL", "n"}
    # meta-action from the answers: s0 TP, s1 FN, s2 FP
    meta = report["braking_text"]["meta_action"]
    assert (meta["tp"], meta["fp"], meta["fn"], meta["tn"]) == (1, 1, 1, 0)

    rule = report["baselines"]["rule"]  # s2 has no rule_action; s1's rule said normal
    assert rule["n"] == 3 and rule["skipped"] == 1
    assert rule["braking"]["precision"] == 1.0 and rule["braking"]["recall"] == 0.5
    assert rule["text"]["decision"]["bleu4"] is None  # baselines generate no text
    normal = report["baselines"]["normal"]
    assert normal["braking"]["precision"] is None and normal["braking"]["recall"] == 0.0
    assert "frame" not in report["baselines"]
    assert any("frame" in n and "train" in n for n in report["notes"])

    md = (out / "report.md").read_text()
    assert "| Method | n | P | R | B4 | M | R-L |" in md
    assert "| preds | 4 | 50.00 | 50.00 |" in md and "| rule | 3 | 100.00 | 50.00 |" in md
    assert "label \\ predicted" in md and "ECE" in md
    for png in ("pr_curve.png", "reliability.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "preds: n=4 P=50.00 R=50.00" in capsys.readouterr().out


def test_threshold_limit_and_no_baselines(hand_case, tmp_path: Path) -> None:
    _, data, pred_path = hand_case
    out = tmp_path / "out"
    assert eval_cli("--predictions", pred_path, "--data", data, "--out", out, "--threshold",
                    "0.8", "--limit", "3", "--baselines", "none", "--no-progress") == 0
    report = json.loads((out / "report.json").read_text())
    assert report["n"] == 3 and report["baselines"] == {}
    b = report["braking"]  # only s0 (0.9) triggers at 0.8
    assert (b["tp"], b["fp"], b["fn"], b["tn"]) == (1, 0, 1, 1)


def test_frame_baseline_runs_on_the_train_split_beside_the_test_file(
        tmp_path: Path, monkeypatch) -> None:
    import types

    samples = make_samples([EB, N], [EB, N])
    data = write_data(tmp_path / "d" / "test.json", samples, with_frames=True)
    write_data(tmp_path / "d" / "train.json", make_samples([N, EB], [N, EB], tag="train"),
               with_frames=True)
    preds = tmp_path / "p.json"
    preds.write_text(json.dumps([{"id": s.id, "brake_probability": 0.5} for s in samples]))
    calls = []

    def fake(train_json, test_json, *, seed=0, epochs=None, progress=True):
        calls.append((Path(train_json), Path(test_json), seed, epochs))
        return [{"id": samples[0].id, "answers": {"decision": "Normal."},
                 "brake_probability": 0.2},
                {"id": samples[1].id, "answers": {"decision": "Normal."},
                 "brake_probability": 0.1}]

    module = types.ModuleType("training.eval.frame_baseline")
    module.frame_baseline_predictions = fake
    monkeypatch.setitem(sys.modules, "training.eval.frame_baseline", module)
    out = tmp_path / "out"
    assert eval_cli("--predictions", preds, "--data", data, "--out", out, "--baselines",
                    "frame", "--seed", "3", "--no-progress") == 0
    assert calls == [(tmp_path / "d" / "train.json", data, 3, None)]
    frame = json.loads((out / "report.json").read_text())["baselines"]["frame"]
    assert frame["n"] == 2 and frame["braking"]["recall"] == 0.0
    assert frame["braking"]["confusion"]["emergency_braking"]["normal"] == 1

    (tmp_path / "d" / "frames" / "train1" / "0.png").unlink()  # a train frame goes missing
    assert eval_cli("--predictions", preds, "--data", data, "--out", out, "--baselines",
                    "frame", "--no-progress") == 0
    report = json.loads((out / "report.json").read_text())
    assert "frame" not in report["baselines"] and len(calls) == 1
    assert any("frame(s) missing" in n and "train1" in n for n in report["notes"])


@pytest.mark.parametrize("case", ["not_array", "unknown_id", "no_data", "bad_field",
                                  "bad_data"])
def test_bad_input_exits_2_naming_the_problem(case: str, hand_case, tmp_path: Path,
                                              capsys) -> None:
    _, data, pred_path = hand_case
    if case == "not_array":
        pred_path.write_text(json.dumps({"id": "x"}))
        expected = "expected a JSON array of predictions"
    elif case == "unknown_id":
        pred_path.write_text(json.dumps([{"id": "nope", "brake_probability": 0.1}]))
        expected = "'nope'"
    elif case == "no_data":
        data = tmp_path / "missing" / "test.json"
        expected = f"data file not found: {data}"
    elif case == "bad_field":
        pred_path.write_text(json.dumps([{"id": "x", "brake_probability": "high"}]))
        expected = "item 0 (id 'x'): brake_probability"
    else:
        data.write_text(json.dumps([{"id": "x"}]))
        expected = "sample 0"
    assert eval_cli("--predictions", pred_path, "--data", data, "--out", tmp_path / "o",
                    "--no-progress") == 2
    err = capsys.readouterr().err
    assert expected in err and "Traceback" not in err
    assert err.startswith("dual-aeb eval: error:")
    if case == "unknown_id":
        assert "not in" in err


# ---- the --model form on the embedded tiny model -----------------------------------------


@pytest.fixture(scope="module")
def tiny_dir() -> Path:
    from services.mllm_aeb.config import default_cache_dir
    from services.mllm_aeb.tiny import ensure_tiny

    return ensure_tiny(default_cache_dir())


def test_model_form_runs_the_tiny_model_as_the_service_does(tiny_dir: Path, tmp_path: Path,
                                                            capsys) -> None:
    from services.mllm_aeb.app import load_runner
    from services.mllm_aeb.config import MLLMSettings
    from services.mllm_aeb.frames import decode_frames, encode_frame
    from services.mllm_aeb.jobs import Job

    samples = make_samples([EB, N, EW, EB], [EB, N, EW, None], frames=3)
    data = write_data(tmp_path / "d" / "test.json", samples, with_frames=True, size=40)
    out = tmp_path / "out"
    assert eval_cli("--model", tiny_dir, "--data", data, "--out", out, "--mode", "decision",
                    "--limit", "3", "--batch-size", "2", "--max-new-tokens", "4",
                    "--baselines", "rule,normal") == 0
    assert "100%" in capsys.readouterr().err  # the progress bar
    preds = json.loads((out / "predictions.json").read_text())
    assert [p["id"] for p in preds] == [s.id for s in samples[:3]]
    assert all(set(p["answers"]) == {"decision"} for p in preds)
    report = json.loads((out / "report.json").read_text())
    assert report["n"] == 3 and report["source"]["mode"] == "decision"
    assert report["method"] == "tiny-dual-aeb"
    assert report["text"]["decision"]["n"] == 3 and report["text"]["scenario"]["n"] == 0
    assert report["braking"]["n"] == 3 and report["baselines"]["rule"]["n"] == 3

    # one sample alone through the service's own decoding gives the same answer and signal
    settings = MLLMSettings(model=tiny_dir, max_new_tokens=4, device="cpu")
    runner = load_runner(settings)
    s = samples[1]
    frames = [encode_frame(Image.open(data.parent / rel)) for rel in s.video]
    pixels = decode_frames(frames, runner.preprocessing, max_frames=settings.limits.max_frames,
                           max_pixels=settings.limits.max_frame_pixels)
    [alone] = runner.run_batch([Job(pixels, s.aeb_prompt, Mode.DECISION)])
    assert preds[1]["brake_probability"] == pytest.approx(alone.brake_probability, abs=1e-4)
    assert preds[1]["answers"]["decision"] == alone.answers["decision"]

    assert eval_cli("--model", tiny_dir, "--data", data, "--out", tmp_path / "full",
                    "--limit", "1", "--max-new-tokens", "3", "--baselines", "none",
                    "--no-progress") == 0
    [full] = json.loads((tmp_path / "full" / "predictions.json").read_text())
    assert set(full["answers"]) == {"scenario", "objects", "decision"}


def test_model_form_bad_input_exits_2(tiny_dir: Path, tmp_path: Path, capsys) -> None:
    samples = make_samples([EB], [EB])
    data = write_data(tmp_path / "test.json", samples)  # no frames on disk
    assert eval_cli("--model", tiny_dir, "--data", data, "--out", tmp_path / "o",
                    "--no-progress") == 2
    err = capsys.readouterr().err
    assert "cannot read frame" in err and samples[0].video[0] in err
    assert eval_cli("--model", tmp_path / "no-model", "--data", data, "--out", tmp_path / "o",
                    "--no-progress") == 2
    assert "model directory not found" in capsys.readouterr().err


def test_without_model_or_predictions_the_default_model_runs(tmp_path: Path) -> None:
    from services.mllm_aeb.config import default_model_dir

    samples = make_samples([EB, N], [EB, N], frames=2)
    data = write_data(tmp_path / "d" / "test.json", samples, with_frames=True, size=40)
    out = tmp_path / "out"
    assert eval_cli("--data", data, "--out", out, "--mode", "decision", "--limit", "1",
                    "--max-new-tokens", "4", "--baselines", "none", "--no-progress") == 0
    report = json.loads((out / "report.json").read_text())
    assert report["source"]["path"] == str(default_model_dir()) and report["n"] == 1
