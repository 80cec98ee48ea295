"""WiSE-FT interpolation: θ(α) = (1 − α) θ_init + α θ_tuned, checked against numpy in float64."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mipstereo import models
from mipstereo.cli import main
from mipstereo.training.growth import grown_state
from mipstereo.training.interpolate import interpolate

TINY = {"width": 0.125, "max_displacement": 4}


def _networks(seed: int = 0, grown: bool = False):
    torch.manual_seed(seed)
    init = models.build("dispnetc", **TINY)
    tuned = models.build("dispnetc", **TINY, correlation_skip=grown)
    return init, tuned


@pytest.mark.parametrize("grown", [False, True])
def test_interpolated_weights_are_the_affine_mix_computed_in_numpy(grown):
    init, tuned = _networks(grown=grown)
    start = {k: v.double().numpy() for k, v in grown_state(init, tuned).items()}
    for alpha in (0.0, 0.3, 1.0):
        mixed = interpolate(init, tuned, alpha).state_dict()
        for key, value in tuned.state_dict().items():
            expected = (1 - alpha) * start[key] + alpha * value.double().numpy()
            np.testing.assert_allclose(mixed[key].double().numpy(), expected, rtol=1e-6, atol=1e-7, err_msg=key)
    if grown:  # the weights the grown network added start at zero: alpha scales tuned's
        c = 2 * TINY["max_displacement"] + 1
        torch.testing.assert_close(interpolate(init, tuned, 0.25).iconv2[0].weight[:, -c:],
                                   0.25 * tuned.iconv2[0].weight[:, -c:].detach())


def test_a_shallower_stereonet_mixes_with_the_kept_layers_of_the_deeper_one_it_started_from():
    torch.manual_seed(0)
    deep = models.build("stereonet", maxdisp=32, width=0.5, groups=4)
    shallow = models.build("stereonet", maxdisp=32, width=0.5, groups=4, depth={"tower": 1, "aggregation": 2})
    mixed = interpolate(deep, shallow, 0.5).state_dict()
    # the last tower convolution sits at features.4 in the shallow one, features.7 in the deep one
    for deep_key, key in (("features.7.weight", "features.4.weight"), ("aggregation.3.weight", "aggregation.1.weight"),
                          ("features.3.conv1.weight", "features.3.conv1.weight")):
        expected = 0.5 * deep.state_dict()[deep_key].double().numpy() + 0.5 * shallow.state_dict()[key].double().numpy()
        np.testing.assert_allclose(mixed[key].double().numpy(), expected, rtol=1e-6, atol=1e-7, err_msg=key)
    with pytest.raises(ValueError, match="cannot interpolate a stereonet"):
        interpolate(shallow, deep, 0.5)  # a deeper network is not a growth


def test_alpha_zero_is_init_s_function_and_bad_inputs_are_refused():
    init, tuned = _networks(grown=True)
    generator = torch.Generator().manual_seed(1)
    left, right = (torch.rand(1, 3, 64, 128, generator=generator) for _ in range(2))
    with torch.no_grad():
        torch.testing.assert_close(interpolate(init, tuned, 0.0)(left, right), init.eval()(left, right),
                                   atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match=r"alpha must be in \[0, 1\]"):
        interpolate(init, tuned, 1.5)
    with pytest.raises(ValueError, match="cannot interpolate a dispnetc"):
        interpolate(tuned, init, 0.5)  # the skip switched off: not a growth


def test_the_command_writes_the_tuned_priors_and_an_interpolation_record(tmp_path, capsys):
    init, tuned = _networks(grown=True)
    priors = {"gyro": {"kind": "gyro", "magnitude": 1.0}}
    a = models.save_checkpoint(tmp_path / "init.pt", init)
    b = models.save_checkpoint(tmp_path / "tuned.pt", tuned, priors, {"steps": {"stage1": 3}})
    out = tmp_path / "mix.pt"
    assert main(["interpolate", str(a), str(b), "--alpha", "0.5", "--out", str(out)]) == 0
    network, saved_priors, metadata = models.load_checkpoint(out)
    assert saved_priors == priors and metadata["steps"] == {"stage1": 3}
    record = metadata["interpolated"]
    assert record["alpha"] == 0.5 and record["init"]["source"] == str(a) and len(record["tuned"]["sha256"]) == 64
    assert network.config == tuned.config
    before = out.read_bytes()
    assert main(["interpolate", str(a), str(b), "--out", str(out)]) != 0  # exists: refused, not replaced
    assert "exists; pass --force" in capsys.readouterr().err and out.read_bytes() == before
