"""`drma-hw agents train --smoke`: a few LoRA steps on a tiny dataset, through the GGUF
conversion and one llama.cpp load (needs the optional [train] extra; skipped without it)."""

from __future__ import annotations

import json

import pytest

from drma_hw.cli import main

pytest.importorskip("torch", reason="the [train] extra (torch CPU, transformers, peft, gguf) is not installed")
pytest.importorskip("peft", reason="the [train] extra is not installed")
pytest.importorskip("transformers", reason="the [train] extra is not installed")


@pytest.mark.slow
def test_smoke_training_writes_an_adapter_llama_cpp_loads_and_a_manifest(tmp_path, capsys) -> None:
    out = tmp_path / "train"
    assert main(["--json", "agents", "train", "--smoke", "--out", str(out), "--ckpt-dir", str(tmp_path / "ckpt")]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["finished"] and m["steps"] == 2 and m["examples_seen"] == 4
    assert (out / "adapter.gguf").stat().st_size == m["adapter"]["bytes"] > 0
    assert m["adapter"]["llama_cpp_load_s"] > 0  # the converted adapter was loaded by llama.cpp
    assert (out / "loss.png").stat().st_size > 0
    saved = json.loads((out / "manifest.json").read_text())
    assert saved["base_model"]["sha256"] == m["base_model"]["sha256"] and len(saved["base_model"]["sha256"]) == 64
    assert saved["dataset"]["files"][0]["sha256"] and saved["hyper"]["rank"] == 4
    assert all(loss > 0 for _, _, loss in saved["loss_curve"])
    # Resuming continues from the checkpoint (a finished run takes no further step).
    assert main(["--json", "agents", "train", "--smoke", "--resume", "--out", str(out), "--ckpt-dir", str(tmp_path / "ckpt")]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["steps"] == 2 and again["loss_curve"] == m["loss_curve"]
    # A warm start takes the LoRA weights of that checkpoint and records where they came from.
    warm = tmp_path / "warm"
    ckpt = tmp_path / "ckpt" / "last.pt"
    assert main(["--json", "agents", "train", "--smoke", "--init-from", str(ckpt), "--out", str(warm), "--ckpt-dir", str(tmp_path / "ckpt2")]) == 0
    w = json.loads(capsys.readouterr().out)
    assert w["init_from"]["steps"] == 2 and len(w["init_from"]["sha256"]) == 64
    assert w["init_from"]["dataset_sha256"] == [saved["dataset"]["files"][0]["sha256"]]


def test_a_warm_start_of_another_lora_shape_is_refused_naming_the_difference(tmp_path) -> None:
    import torch

    from drma_agents.finetune import TrainConfig, TrainingError, _warm_start

    ckpt = tmp_path / "last.pt"
    torch.save({"identity": {"rank": 16, "alpha": 32, "top_layers": 12}, "lora": {}, "state": {"step": 5, "examples": 40}}, ckpt)
    cfg = TrainConfig([], str(tmp_path), str(tmp_path), rank=4, alpha=8, top_layers=12, init_from=str(ckpt))
    with pytest.raises(TrainingError, match="rank 16 there, 4 here"):
        _warm_start(cfg, model=None)
    with pytest.raises(TrainingError, match="no such checkpoint"):
        _warm_start(TrainConfig([], str(tmp_path), str(tmp_path), init_from=str(tmp_path / "none.pt")), model=None)


def test_train_without_a_dataset_is_a_clear_error(tmp_path, capsys) -> None:
    assert main(["agents", "train", "--out", str(tmp_path)]) == 2
    assert "needs --dataset" in capsys.readouterr().err
