"""The default model's export (half precision, loadable by the service) and its card."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from training import default_model


def test_export_half_keeps_a_loadable_model(tmp_path: Path) -> None:
    import torch

    from services.mllm_aeb.model import DualAEBModel
    from services.mllm_aeb.tiny import build_tiny

    src = build_tiny(tmp_path / "src")
    out = default_model.export_half(src, tmp_path / "out")
    from safetensors import safe_open
    with safe_open(str(out / "model.safetensors"), "pt") as f:
        assert {f.get_tensor(k).dtype for k in f.keys()} == {torch.float16}
    model = DualAEBModel.from_pretrained(out, device="cpu", dtype="auto")
    assert next(model.llava.parameters()).dtype == torch.float32  # served in fp32 on a CPU
    ref = DualAEBModel.from_pretrained(src, device="cpu", dtype="float32")
    a = dict(model.llava.named_parameters())
    for name, p in ref.llava.named_parameters():
        assert torch.allclose(a[name], p, atol=2e-3, rtol=1e-2), name
    assert (out / "brake_head.safetensors").is_file()
    assert model.name == default_model.MODEL_NAME


def test_model_card_names_data_recipe_metrics_and_limits(tmp_path: Path) -> None:
    manifest = {"generator": "sim-data-1", "seed": 0,
                "train": {"samples": 900, "episodes": 100, "wrong_prompt_share": 0.5,
                          "by_class": {"normal": 300}}}
    (tmp_path / "train_log.jsonl").write_text("\n".join(json.dumps(
        {"step": i, "loss": 3.0 - i, "lm_loss": 2.0, "brake_loss": 0.5, "seconds": 1.5})
        for i in range(1, 3)) + "\n")
    decision = {"n": 240, "braking": {"precision": 0.91, "recall": 0.88, "f1": 0.895},
                "baselines": {"rule": {"braking": {"precision": 0.7, "recall": 0.95}}}}
    full = {"n": 120, "braking": {"precision": 0.5, "recall": 0.25},
            "text": {"scenario": {"bleu4": 0.3, "meteor": 0.45, "rougeL": 0.5},
                     "decision": {"bleu4": 0.4, "meteor": None, "rougeL": 0.6}}}
    card = default_model.model_card(manifest, tmp_path,
                                    {"decision": decision, "full": full})
    for needle in ("900 training samples", f"--max-steps {default_model.RECIPE['max_steps']}",
                   "2 optimizer steps", "--mode decision` (the gateway's), 240 samples",
                   "| this model | 0.910 | 0.880 | 0.895 | - |", "| rule | 0.700 | 0.950",
                   "--mode full`, 120 samples (braking precision 0.500, recall 0.250)",
                   "| scenario | 0.300 | 0.450 | 0.500 |", "| objects | - | - | - |",
                   "| decision | 0.400 | - | 0.600 |", "## Limits", "simulator"):
        assert needle in card, needle
    assert "## Open-loop metrics" not in default_model.model_card(manifest, tmp_path, None)


@pytest.mark.parametrize("flag", ["--data", "--out", "--max-steps"])
def test_the_command_takes_its_flags(flag: str) -> None:
    from cli.main import build_parser

    args = build_parser().parse_args(["build-default-model", flag, "7" if "steps" in flag
                                      else "/tmp/x"])
    assert args.handler is default_model.run
