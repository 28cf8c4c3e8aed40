"""The convolutional autoencoder (cae.py) and WRe-CTDG on its latents (wre_ctdg.py --cae): the
thesis' widths (§5.3.1), the background mask of the loss (§5.4.2), the exported graph being
encode, Algorithm 1 on the latents and decode, and the refusals of mismatched inputs."""

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from ctdg_train import cae, export, wre_ctdg
from ctdg_train.__main__ import main as cli

INPUTS = ("state", "next_state", "action", "cf_action")


def test_widths_and_latent_are_the_thesis():
    model = cae.ConvAutoencoder(3, 128, 128, base=8, bottleneck=1)
    convs = [m for m in model.encoder.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs[::2][:5]] == [8, 16, 32, 64, 128] and convs[-1].out_channels == 1
    ups = [m for m in model.decoder.modules() if isinstance(m, torch.nn.ConvTranspose2d)]
    assert [u.in_channels for u in ups] == [128, 64, 32, 16, 8] and all(u.stride == (2, 2) for u in ups)
    assert model.latent_dim == 16  # 1 channel on a 4x4 grid at 128x128
    x = torch.rand(2, 3, 128, 128)
    phi = model.eval().encode(x)
    assert phi.shape == (2, 16)
    rec = model.decode(phi)
    assert rec.shape == x.shape and 0 <= rec.min() and rec.max() <= 1
    with pytest.raises(ValueError, match="divisible by 32"):
        cae.ConvAutoencoder(3, 48, 48)


def test_the_mask_weighs_background_pixels_less():
    bg = torch.zeros(1, 1, 2, dtype=torch.uint8)
    frames = torch.tensor([[[[0, 255]]]], dtype=torch.uint8)  # one background, one foreground pixel
    w = cae.weights(frames, bg, 0.1)
    assert w.tolist() == [[[[pytest.approx(0.1), 1.0]]]]
    rec, target = torch.tensor([[[[1.0, 0.0]]]]), torch.tensor([[[[0.0, 1.0]]]])
    # both pixels err by 1: (0.1 * 1 + 1 * 1) / (0.1 + 1)
    assert cae.weighted_mse(rec, target, w).item() == pytest.approx(1.0)
    rec = torch.tensor([[[[1.0, 1.0]]]])  # only the background pixel errs
    assert cae.weighted_mse(rec, target, w).item() == pytest.approx(0.1 / 1.1)


def test_training_logs_each_dataset_and_keeps_its_split(image_run):
    ckpt = cae.load_checkpoint(image_run / "cae")[1]
    assert set(ckpt["val"]) == {"Acrobot-v1", "iteration"}
    v = ckpt["val"]["Acrobot-v1"]
    assert v["mse_255"] == pytest.approx(v["mse"] * 255 ** 2) and v["mse_fg"] > 0
    header = (image_run / "cae" / "log.csv").read_text().splitlines()[0]
    assert header == "iteration,train_loss,Acrobot-v1_mse,Acrobot-v1_mse_255,Acrobot-v1_mse_fg,seconds"


def test_export_is_encode_abduct_predict_decode(image_run):
    """The ONNX graph equals D_s(WReCTDG(E_s(frames))) computed step by step in torch."""
    model, ckpt = wre_ctdg.load_checkpoint(image_run / "wre-ctdg")
    assert isinstance(model, wre_ctdg.LatentWReCTDG)
    meta = {p.key: p.value for p in onnx.load(image_run / "wre-ctdg.onnx").metadata_props}
    assert meta["ctdg.framework"] == "wre-ctdg" and meta["ctdg.image_shape"] == "3,32,32"
    assert float(meta["ctdg.val_mae_state"]) == pytest.approx(ckpt["val"]["mae_state"])  # pixels, not latents
    inputs = {k: v.numpy() for k, v in ckpt["val_sample"].items()}
    session = ort.InferenceSession(str(image_run / "wre-ctdg.onnx"), providers=["CPUExecutionProvider"])
    frame, reward, noise = session.run(["cf_next_state", "cf_reward", "noise"], inputs)
    s, n, a, a_cf = (torch.from_numpy(inputs[k]) for k in INPUTS)
    with torch.no_grad():
        phi = torch.stack([model.cae.encode(s[:, 3 * i:3 * i + 3]) for i in range(2)], dim=1)  # [B, N_S, L]
        u, _ = model.wre.encode(model.wre.z_next(model.cae.encode(n)), phi, a)                  # abduction
        z_cf = model.wre.generate(u, phi, a_cf)                                                # prediction
        want = model.cae.decode(model.wre.next_mean + model.wre.next_std * z_cf)
    assert noise.shape == (len(s), model.cae.latent_dim)
    # u is in units of each latent's spread, which divides the convolutions' rounding
    tolerance = export.latent_noise_atol(model)
    np.testing.assert_allclose(noise, u.numpy(), rtol=tolerance, atol=tolerance)
    np.testing.assert_allclose(frame, want.numpy(), atol=1e-3)
    assert reward.shape == (len(s), 1)


def test_wre_ctdg_refuses_images_without_a_cae_and_a_cae_on_numbers(image_run, dataset_path, tmp_path):
    with pytest.raises(ValueError, match="has image states: train a CAE"):
        cli(["wre-ctdg", "--data", str(image_run / "images.mcap"), "--out", str(tmp_path / "a"), "--iterations", "1"])
    with pytest.raises(ValueError, match="numeric states: there are no frames"):
        cli(["wre-ctdg", "--data", str(dataset_path), "--cae", str(image_run / "cae"), "--out", str(tmp_path / "b"),
             "--iterations", "1"])
    with pytest.raises(ValueError, match="numeric states: a CAE encodes image frames"):
        cli(["cae", "--data", str(dataset_path), "--out", str(tmp_path / "c"), "--iterations", "1"])


def test_wre_ctdg_refuses_a_cae_of_another_frame_size(image_run, tmp_path):
    other = tmp_path / "other.mcap"
    cli(["collect", "--env", "acrobot", "--render", "64", "--transitions", "505", "--seed", "6", "--out", str(other)])
    with pytest.raises(ValueError, match="encodes frames of 3x32x32, .* has 3x64x64"):
        cli(["wre-ctdg", "--data", str(other), "--cae", str(image_run / "cae"), "--out", str(tmp_path / "w"),
             "--iterations", "1"])
    with pytest.raises(ValueError, match="one frame size"):
        cli(["cae", "--data", str(other), str(image_run / "images.mcap"), "--out", str(tmp_path / "c"),
             "--iterations", "1"])


def test_wre_ctdg_refuses_a_cae_that_held_back_other_episodes_of_its_dataset(image_run, tmp_path):
    """The CAE trained on images.mcap with seed 0 and val_fraction 0.1: WRe-CTDG on the same file
    with another split would be scored on frames the CAE trained on."""
    data, run = image_run / "images.mcap", image_run / "cae"
    for flags in (["--seed", "1"], ["--val-fraction", "0.2"]):
        with pytest.raises(ValueError, match="was trained on .*images.mcap with seed 0 and val_fraction 0.1"):
            cli(["wre-ctdg", "--data", str(data), "--cae", str(run), "--out", str(tmp_path / "w"), "--iterations",
                 "1", *flags])
    cae_args = cae.load_checkpoint(run)[1]["args"]
    # the same file by another spelling is the same file; another file may have any split
    with pytest.raises(ValueError, match="its validation episodes would include frames the CAE trained on"):
        wre_ctdg.check_cae_split(cae_args, wre_ctdg.Args(data=str(data.parent / "." / data.name), out="", seed=1))
    wre_ctdg.check_cae_split(cae_args, wre_ctdg.Args(data=str(tmp_path / "other.mcap"), out="", seed=1))
