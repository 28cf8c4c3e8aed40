"""The image S-CTDG (s_ctdg_image.py): the U-Net's widths are the thesis' (§5.3.2), an untrained
generator copies the factual frame, a tiny run trains and exports with the contract's image
interface, and onnxruntime reproduces torch on real frames. `ctdg-infer augment` and `validate`
on image states, with both image frameworks (conftest's image_run)."""

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from ctdg_train.__main__ import main as cli
from ctdg_train.s_ctdg_image import ImageSCTDG, UNet, load_checkpoint


def test_unet_widths_are_the_thesis():
    unet = UNet(c_in=11, c_out=3, base=8)
    assert [b[0].in_channels for b in unet.down] == [11, 8, 16, 32, 64]
    # up blocks read the upsampled level and its skip: 16 base x 2, 8 base x 2, ..., base x 2
    assert [b[0].in_channels for b in [*unet.up, unet.last]] == [256, 128, 64, 32, 16]
    assert unet(torch.zeros(2, 11, 64, 64)).shape == (2, 3, 64, 64)


def test_an_untrained_generator_copies_the_factual_frame():
    model = ImageSCTDG(stack_len=2, channels=3, height=32, width=32, action_dim=3, base=4).eval()
    rng = np.random.default_rng(0)
    next_state = torch.from_numpy(rng.uniform(0, 1, (5, 3, 32, 32)).astype(np.float32))
    action = torch.eye(3)[[0, 1, 2, 0, 1]]
    cf, reward = model(torch.rand(5, 6, 32, 32), next_state, action, action.roll(1, 0))
    torch.testing.assert_close(cf, next_state, rtol=0, atol=0)
    assert reward.shape == (5, 1)
    with pytest.raises(ValueError, match="divisible by 32"):
        ImageSCTDG(2, 3, 48, 48, 3)


def test_export_has_the_image_interface_and_matches_torch(image_run):
    run = image_run
    proto = onnx.load(run / "s-ctdg.onnx")
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["ctdg.state_kind"] == "image" and meta["ctdg.image_shape"] == "3,32,32"
    assert meta["ctdg.framework"] == "s-ctdg" and "ctdg.state_dim" not in meta
    model, ckpt = load_checkpoint(run / "s-ctdg")
    inputs = {k: v.numpy() for k, v in ckpt["val_sample"].items()}
    assert inputs["state"].shape[1:] == (6, 32, 32) and inputs["next_state"].shape[1:] == (3, 32, 32)
    session = ort.InferenceSession(str(run / "s-ctdg.onnx"), providers=["CPUExecutionProvider"])
    cf, reward = session.run(["cf_next_state", "cf_reward"], inputs)
    with torch.no_grad():
        want_cf, want_reward = model(*(torch.from_numpy(inputs[k]) for k in ("state", "next_state", "action", "cf_action")))
    assert cf.shape == want_cf.shape and 0 <= cf.min() and cf.max() <= 1
    np.testing.assert_allclose(cf, want_cf.numpy(), atol=1e-3)
    np.testing.assert_allclose(reward, want_reward.numpy(), atol=1e-3)
    log = (run / "s-ctdg" / "log.csv").read_text().splitlines()
    assert log[0].startswith("iteration,train_loss,val_mae_state,copy_mae_state,val_mae_state_fg") and len(log) == 2


@pytest.mark.parametrize("framework", ["s-ctdg", "wre-ctdg"])
@pytest.mark.parametrize("backend", ["tract", "ort-cpu"])
def test_ctdg_infer_augments_images_and_matches_onnxruntime(image_run, tmp_path, backend, framework):
    """`ctdg-infer augment` on image states: every input record kept, the generated frames on
    /ctdg/counterfactual_frames before the transitions naming them, and each one onnxruntime's
    output on the same inputs after PNG quantisation (within one level of 1/255)."""
    import subprocess

    from conftest import ctdg_infer
    from ctdg_train import frames
    from ctdg_train.dataset import read_dataset

    run, model = image_run, str(image_run / f"{framework}.onnx")
    out = tmp_path / "augmented.mcap"
    done = subprocess.run([str(ctdg_infer()), "augment", model, str(run / "images.mcap"), "-o",
                           str(out), "--factor", "3", "--seed", "2", "--backend", backend, "--batch", "64"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    before, after = read_dataset(run / "images.mcap", frames=True), read_dataset(out, frames=True)
    assert len(after) == len(before) and len(after.generated) == 2 * len(before)
    assert all(np.array_equal(after.frames[i], f) for i, f in before.frames.items())
    g = after.generated
    assert set(after.frames) - set(before.frames) == {int(i) for i in g.next_frame_id}
    assert (g.next_frame_id >= 2 ** 63).all() and (g.state_frames == before.state_frames[g.source_index]).all()
    src = g.source_index.astype(np.int64)
    pixels = lambda ids: frames.to_model(np.stack([before.frames[int(i)] for i in ids]))
    inputs = {"state": pixels(before.state_frames[src].ravel()).reshape(len(src), -1, 32, 32),
              "next_state": pixels(before.next_frame_id[src]), "action": before.action[src], "cf_action": g.action}
    session = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    cf, reward = session.run(["cf_next_state", "cf_reward"], inputs)
    generated = np.stack([after.frames[int(i)] for i in g.next_frame_id]).astype(int)
    assert np.abs(generated - frames.from_model(cf).astype(int)).max() <= 1
    # the engines' parity tolerance, 1e-4 relative beside 1e-4 absolute (tests/cli.rs): tract's
    # AVX-512 convolutions sum in another order than onnxruntime's
    np.testing.assert_allclose(g.reward, reward[:, 0], rtol=1e-4, atol=1e-4)
    # strips of the output: every generated transition has its ground truth on Acrobot
    from PIL import Image

    from ctdg_train.strips import triples

    assert len(triples(after)) == len(g)
    cli(["strips", str(out), "--out", str(tmp_path / "strips.png"), "--rows", "2", "--scale", "1"])
    assert Image.open(tmp_path / "strips.png").size == (4 * 32 + 3 * 4, 2 * (32 + 4))


@pytest.mark.parametrize("framework", ["s-ctdg", "wre-ctdg"])
def test_validate_scores_images_beside_copy_on_all_pixels_and_the_foreground(image_run, framework):
    run = image_run
    from ctdg_train import frames
    from ctdg_train.dataset import read_dataset
    from ctdg_train.validate import score

    m = score(str(run / f"{framework}.onnx"), str(run / "images.mcap"))
    ds = read_dataset(run / "images.mcap", frames=True)
    true = frames.to_model(np.stack([ds.frames[int(i)] for i in ds.cf_next_frame_id]))
    factual = frames.to_model(np.stack([ds.frames[int(i)] for i in ds.next_frame_id[ds.cf_source]]))
    assert m["pairs"] == len(ds.cf_source)
    assert m["copy_mae_state"] == pytest.approx(np.abs(factual - true).mean(), rel=1e-5)
    # the foreground is a small part of a rendered Acrobot frame, where a copy errs most
    assert 0 < m["foreground_share"] < 0.2 and m["copy_mae_state_fg"] > 5 * m["copy_mae_state"]
