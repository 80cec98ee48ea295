"""``mipstereo adapt`` on the bundled 1/8-size Aloe: a checkpoint with priors and a card that load, the GT
never read, an interrupted run resumed to the same weights as an uninterrupted one, and a failed run
leaving nothing that blocks its retry; plus the temporal target on a short synthetic sequence."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from mipstereo import adapt as adapt_module
from mipstereo import models
from mipstereo.adapt import AdaptConfig, adapt, card_path, work_folder
from mipstereo.cli import main
from mipstereo.data import LazyFrames, middlebury

ALOE = Path(__file__).parent / "data" / "aloe-eighth"
BASE = models.DEFAULT_MODEL  # what `adapt` starts from without --model


def _weights(model: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in model.parameters()])


def _aloe_without_reading_gt():
    seq = middlebury.load(ALOE)

    def refuse(i: int) -> np.ndarray:
        raise AssertionError("adapt read the ground truth")

    return replace(seq, disparity=LazyFrames(refuse, 1, seq.size, np.float32))


def test_cli_writes_a_loadable_checkpoint_with_priors_and_card(tmp_path, one_torch_thread, capsys):
    out = tmp_path / "aloe-adapted.pt"
    rc = main(["adapt", str(ALOE), "--out", str(out), "--steps", "2", "--checkpoint-every", "1"])
    assert rc == 0, capsys.readouterr().err
    base, adapted = models.load(BASE), models.load(out)
    assert adapted.priors == base.priors and adapted.priors  # the GP priors travel with the network
    assert not torch.equal(_weights(base), _weights(adapted))
    info = adapted.metadata["adapt"]
    assert info["steps"] == 2 and info["adapted_from"] == BASE and info["sources"][0]["name"] == "aloe-eighth"
    card = card_path(out).read_text()
    assert "aloe-eighth" in card and "mipstereo adapt" in card and "| photometric |" in card
    assert not work_folder(out).exists()  # the resumable checkpoints are gone once the result is written
    # a second run does not silently replace the result
    assert main(["adapt", str(ALOE), "--out", str(out), "--steps", "1"]) == 2
    assert "exists; pass --force" in capsys.readouterr().err


def test_ground_truth_is_never_read(tmp_path, one_torch_thread):
    adapt(models.load(BASE), [_aloe_without_reading_gt()], tmp_path / "m.pt", AdaptConfig(steps=1), progress=False)
    assert (tmp_path / "m.pt").is_file()


class _Interrupt(Exception):
    pass


@pytest.mark.slow
def test_interrupted_run_resumes_to_the_uninterrupted_weights(tmp_path, one_torch_thread, monkeypatch):
    config = AdaptConfig(steps=3, checkpoint_every=2)
    seq = middlebury.load(ALOE)
    straight = adapt(models.load(BASE), [seq], tmp_path / "straight.pt", config, progress=False)

    original, calls = adapt_module.loss_terms, []

    def dies_at_step_3(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise _Interrupt
        return original(*args, **kwargs)

    out = tmp_path / "resumed.pt"
    monkeypatch.setattr(adapt_module, "loss_terms", dies_at_step_3)
    with pytest.raises(_Interrupt):
        adapt(models.load(BASE), [seq], out, config, progress=False)
    monkeypatch.setattr(adapt_module, "loss_terms", original)
    assert not out.exists() and not card_path(out).exists()
    assert (work_folder(out) / "step-00000002.pt").is_file()

    adapt(models.load(BASE), [seq], out, config, resume=True, progress=False)
    torch.testing.assert_close(_weights(models.load(out)), _weights(models.load(straight)), rtol=1e-5, atol=1e-6)
    assert models.load(out).metadata["adapt"]["steps"] == 3


def test_a_failed_run_does_not_block_a_fresh_retry(tmp_path, one_torch_thread, monkeypatch, capsys):
    out = tmp_path / "m.pt"
    config = AdaptConfig(steps=2, checkpoint_every=1)
    original = adapt_module.loss_terms
    calls = []

    def dies_at_step_2(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise _Interrupt
        return original(*args, **kwargs)

    monkeypatch.setattr(adapt_module, "loss_terms", dies_at_step_2)
    with pytest.raises(_Interrupt):
        adapt(models.load(BASE), [middlebury.load(ALOE)], out, config, progress=False)
    monkeypatch.setattr(adapt_module, "loss_terms", original)
    # without --resume the checkpoints are kept (as train and infer keep theirs); --force starts afresh
    assert main(["adapt", str(ALOE), "--out", str(out), "--steps", "1"]) == 2
    assert "pass --resume to continue it, or pass --force" in capsys.readouterr().err
    assert main(["adapt", str(ALOE), "--out", str(out), "--steps", "1", "--force"]) == 0
    assert "discarding the checkpoints of an earlier run" in capsys.readouterr().err
    assert models.load(out).metadata["adapt"]["steps"] == 1


def test_resume_with_other_settings_is_refused(tmp_path, one_torch_thread, monkeypatch):
    out = tmp_path / "m.pt"
    seq = middlebury.load(ALOE)
    monkeypatch.setattr(adapt_module, "_card", lambda *a: (_ for _ in ()).throw(_Interrupt()))
    with pytest.raises(_Interrupt):
        adapt(models.load(BASE), [seq], out, AdaptConfig(steps=2, checkpoint_every=1), progress=False)
    with pytest.raises(ValueError, match=r"cannot resume .*step-00000001.state.pt: its config"):
        adapt(models.load(BASE), [seq], out, AdaptConfig(steps=2, checkpoint_every=1, lr=1e-3), resume=True,
              progress=False)


@pytest.mark.slow
def test_sequences_get_a_temporal_target_from_the_fused_prediction(tmp_path, one_torch_thread):
    from mipstereo.data import synthetic

    seq = synthetic.render("handheld", 3, size=(64, 128), seed=1)
    adapt(models.load(BASE), [seq], tmp_path / "m.pt", AdaptConfig(steps=2, temporal_weight=0.5), progress=False)
    info = models.load(tmp_path / "m.pt").metadata["adapt"]
    assert info["sources"][0]["temporal_prior"] == "gyro"
    assert info["loss_summary"]["last_tenth"]["temporal"] > 0


def test_bad_options_are_clear_errors(tmp_path, capsys):
    assert main(["adapt", str(ALOE), "--out", str(tmp_path / "m.pt"), "--steps", "0"]) == 2
    assert "steps must be >= 1" in capsys.readouterr().err
    assert main(["adapt", str(tmp_path / "nothing"), "--out", str(tmp_path / "m.pt")]) == 2
    assert "no such sequence" in capsys.readouterr().err
    assert main(["adapt", str(ALOE), "--out", str(tmp_path / "no" / "m.pt"), "--steps", "1"]) == 2
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.slow
def test_online_estimates_each_frame_before_adapting_on_it(tmp_path, one_torch_thread):
    from mipstereo.data import synthetic
    from mipstereo.fusion import SequenceEstimator

    seq = synthetic.render("handheld", 2, size=(64, 128), seed=3)
    plain = SequenceEstimator(models.load(BASE), prior="none").run(seq).disparity
    out = tmp_path / "online.pt"
    result, = adapt_module.adapt_online(models.load(BASE), [seq], AdaptConfig(), steps_per_frame=2, out=out,
                                        progress=False)
    # frame 0 is estimated by the untouched network; frame 1 by the network after 2 steps on frame 0
    np.testing.assert_allclose(result.disparity[0], plain[0], atol=1e-4)
    assert np.abs(result.disparity[1] - plain[1]).max() > 1e-3
    assert len(result.log) == 4 and result.seconds.shape == (2,)
    info = models.load(out).metadata["adapt"]
    assert info["online_steps_per_frame"] == 2 and "online" in card_path(out).read_text()
