"""``mipstereo fit-prior`` and prior files.

The marginal likelihood is checked against a dense Gaussian log-density written here with SciPy
(scipy.stats.multivariate_normal over each latent dimension, covariance from the Matérn-3/2 formula
of eq. ``gyrokernel``), independent of mipstereo.gp's Kalman-filter evaluation.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from mipstereo import gp, models
from mipstereo.cli import main
from mipstereo.data import folder
from mipstereo.fusion import SequenceEstimator, prior_inputs
from mipstereo.gp import load_prior_file, save_prior_file
from train_fixtures import shifted_sequence

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _matern(d: np.ndarray, magnitude: float, lengthscale: float) -> np.ndarray:
    r = np.sqrt(3.0) * np.abs(d) / lengthscale
    return magnitude * (1.0 + r) * np.exp(-r)


def dense_log_likelihood(y: np.ndarray, inputs: np.ndarray, prior: dict) -> float:
    """log p(Y) = sum_d log N(Y[:, d]; 0, K + σ² I), Y [N, D]; K from a prior dict (matern32 or product)."""
    x = np.asarray(inputs, dtype=np.float64)
    if prior["kernel"] == "product":
        (f1, f2) = prior["factors"]
        cov = (_matern(x[:, None, 0] - x[None, :, 0], f1["magnitude"], f1["lengthscale"])
               * _matern(x[:, None, 1] - x[None, :, 1], f2["magnitude"], f2["lengthscale"]))
    else:
        cov = _matern(x[:, None] - x[None, :], prior["magnitude"], prior["lengthscale"])
    cov = cov + prior["noise_var"] * np.eye(len(x))
    return float(multivariate_normal(mean=np.zeros(len(x)), cov=cov).logpdf(y.T).sum())


def test_fit_prior_increases_the_marginal_likelihood_and_writes_a_loadable_file(tmp_path, capsys):
    seq_dir = folder.save(shifted_sequence(4, n=10), tmp_path / "seq")
    torch.manual_seed(0)
    network = models.build("dispnetc", width=0.125, max_displacement=4)
    models.save_checkpoint(tmp_path / "net.pt", network)
    out = tmp_path / "camera.prior.json"
    code = main(["fit-prior", str(seq_dir), "--model", str(tmp_path / "net.pt"), "--prior", "gyro,time*gyro",
                 "--out", str(out), "--steps", "40", "--no-progress", "--device", "cpu"])
    assert code == 0
    assert "wrote" in capsys.readouterr().out
    priors = load_prior_file(out)
    assert set(priors) == {"gyro", "time*gyro"}
    content = json.loads(out.read_text())
    seq = folder.load(seq_dir)
    with torch.no_grad():
        encoded = SequenceEstimator(models.load(tmp_path / "net.pt"), "none").encode(seq)
    y = encoded.store.latents.double().numpy()
    encoded.close()
    for kind in ("gyro", "time*gyro"):
        inputs = prior_inputs(seq, kind)
        initial = content["metadata"]["initial"][kind]
        before, after = dense_log_likelihood(y, inputs, initial), dense_log_likelihood(y, inputs, priors[kind])
        assert after > before + 1.0, (kind, before, after)
        reported = content["metadata"]["log_marginal_likelihood"][kind]
        np.testing.assert_allclose([reported["initial_per_value"], reported["fitted_per_value"]],
                                   [before / y.size, after / y.size], rtol=1e-6)


def test_fit_prior_rejects_what_it_cannot_fit(tmp_path):
    with pytest.raises(ValueError, match="fit-prior fits time, gyro, pose, time\\*gyro"):
        import argparse

        from mipstereo.commands import fit_prior

        parser = argparse.ArgumentParser()
        fit_prior.add_arguments(parser)
        fit_prior.run(parser.parse_args([str(tmp_path), "--prior", "pose-full"]))


def test_prior_file_round_trip_and_errors(tmp_path):
    priors = {"gyro": gp.GPPrior(gp.Matern32(0.5, 0.2), 0.1).to_dict(),
              "time*gyro": gp.GPPrior(gp.Product(gp.Matern32(1.0, 2.0), gp.Matern32(0.5, 0.3)), 0.2).to_dict()}
    path = save_prior_file(tmp_path / "p.json", priors, {"note": "test"})
    assert load_prior_file(path) == priors
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.json"]  # no temporary file left behind
    content = json.loads(path.read_text())
    assert (content["format"], content["version"], content["metadata"]) == ("mipstereo-prior", 1, {"note": "test"})

    bad = tmp_path / "bad.json"
    with pytest.raises(FileNotFoundError, match="prior file not found"):
        load_prior_file(tmp_path / "missing.json")
    bad.write_text('{"format": "mipstereo-prior",\n "version": 1,,}')
    with pytest.raises(ValueError, match=r"bad\.json: not valid JSON \(line 2"):
        load_prior_file(bad)
    bad.write_text(json.dumps({"format": "something-else", "version": 1, "priors": priors}))
    with pytest.raises(ValueError, match="not a mipstereo prior file"):
        load_prior_file(bad)
    bad.write_text(json.dumps({"format": "mipstereo-prior", "version": 2, "priors": priors}))
    with pytest.raises(ValueError, match="version 2 is not supported"):
        load_prior_file(bad)
    broken = {"gyro": {**priors["gyro"], "lengthscale": -1.0}}
    bad.write_text(json.dumps({"format": "mipstereo-prior", "version": 1, "priors": broken}))
    with pytest.raises(ValueError, match=r"bad\.json: prior 'gyro' is not valid GP hyperparameters"):
        load_prior_file(bad)
    with pytest.raises(ValueError, match="metadata must be JSON-serialisable"):
        save_prior_file(tmp_path / "q.json", priors, {"x": float("nan")})
    assert not (tmp_path / "q.json").exists()


def test_fit_prior_fits_every_level_its_own_prior(tmp_path):
    """levels=all: each declared level gets a prior whose likelihood (SciPy, on that level's codes) beats its start."""
    from mipstereo.fit_prior import FitPriorConfig, fit_priors

    seq = shifted_sequence(4, n=8)
    torch.manual_seed(0)
    network = models.build("dispnetc", width=0.125, max_displacement=4)
    fit = fit_priors(network, seq, FitPriorConfig(priors=("time",), levels="all", steps=30, progress=False,
                                                   init="latents", max_dims=512))
    fitted, start = fit.priors["time"], fit.initial["time"]
    assert set(fitted["levels"]) == set(network.fusion_levels) - {"conv6b"}
    inputs = prior_inputs(seq, "time")
    with torch.no_grad():
        encoded = SequenceEstimator(network, "time", levels="all").encode(seq)
        latent, skips = encoded.store.latents.numpy(), [encoded.store.get_skips(i) for i in range(len(seq))]
        encoded.close()
    codes = {"conv6b": latent, **{name: np.stack([s[name].reshape(-1).numpy() for s in skips])
                                   for name in fitted["levels"]}}
    for name, y in codes.items():
        level_fit = fitted if name == "conv6b" else fitted["levels"][name]
        level_start = start if name == "conv6b" else start["levels"][name]
        columns = np.sort(np.random.default_rng(0).choice(y.shape[1], 512, replace=False)) if y.shape[1] > 512 else ...
        y_fit = y[:, columns].astype(np.float64)
        assert dense_log_likelihood(y_fit, inputs, level_fit) > dense_log_likelihood(y_fit, inputs, level_start)
    assert len({round(fitted["levels"][n]["lengthscale"], 6) for n in fitted["levels"]}) > 1
