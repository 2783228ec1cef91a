"""U-Net, soft IoU loss, training, weights files and the Segmenter."""

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from endo_drake.paths import MODELS_DIR
from endo_drake.vision.segmentation import Segmenter, WeightsError, save_weights
from endo_drake.vision.synthetic import random_scene
from endo_drake.vision.train import TrainConfig, small_part_weights, tool_iou, train
from endo_drake.vision.unet import (
    COMPACT,
    PAPER,
    UNet,
    UNetConfig,
    cross_entropy_loss,
    dead_channels,
    deepen,
    fused_for_inference,
    revive_dead_channels,
    soft_iou_loss,
    thin_full_res,
    widen,
)

TINY = UNetConfig("tiny", 4, 3, input_size=64)


def test_configs():
    assert PAPER.channels() == [32, 64, 128, 256, 512] and COMPACT.base_channels < 32
    m = UNet(PAPER)
    drops = [mod for mod in m.modules() if isinstance(mod, torch.nn.Dropout2d)]
    assert drops and all(d.p == 0.5 for d in drops)  # only the 512-channel layers
    assert UNet(COMPACT)(torch.rand(1, 3, 64, 64)).shape == (1, 2, 64, 64)


def test_soft_iou_loss_is_one_minus_iou_on_hard_masks_and_differentiable():
    rng = np.random.default_rng(0)
    t = torch.from_numpy(rng.random((2, 16, 16)) < 0.3)
    p = torch.from_numpy(rng.random((2, 16, 16)) < 0.4)
    logits = torch.stack([(~p).float(), p.float()], dim=1) * 50.0  # hard probabilities
    iou_tool = ((p & t).sum() / (p | t).sum()).item()  # pooled over the batch
    iou_back = ((~p & ~t).sum() / (~p | ~t).sum()).item()
    expected = 1 - np.mean([iou_tool, iou_back])
    assert abs(soft_iou_loss(logits, t).item() - expected) < 1e-5
    x = torch.zeros(1, 2, 8, 8, requires_grad=True)
    soft_iou_loss(x, torch.ones(1, 8, 8)).backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    assert tool_iou(logits, t) == pytest.approx(
        (p & t).sum().item() / (p | t).sum().item())


def test_cross_entropy_moves_the_pixels_the_soft_iou_loss_leaves_stuck():
    """A tool pixel the model is sure is background (p = 1e-9): the soft IoU's gradient on its
    logits is about p, the cross-entropy's about 1. Soft targets of 0 and 1 give the same loss
    as integer labels."""
    t = torch.zeros(1, 8, 8, dtype=torch.long)
    t[0, 2:6, 2:6] = 1
    logits = torch.stack([t == 0, t == 1], dim=1).float() * 10.0  # right, confident
    logits[0, 0, 3, 3], logits[0, 1, 3, 3] = 10.0, -10.7  # a tool pixel, p_tool ~ 1e-9
    grads = {}
    for name, loss in (("iou", soft_iou_loss), ("ce", cross_entropy_loss)):
        x = logits.clone().requires_grad_(True)
        loss(x, t).backward()
        grads[name] = x.grad[0, 1, 3, 3].item() * (64 if name == "ce" else 1)  # per pixel
    assert abs(grads["iou"]) < 1e-7 and grads["ce"] == pytest.approx(-1.0, abs=1e-3)
    expected = torch.nn.functional.cross_entropy(logits, t)
    assert cross_entropy_loss(logits, t).item() == pytest.approx(expected.item(), rel=1e-6)
    assert cross_entropy_loss(logits, t.float()).item() == pytest.approx(expected.item(),
                                                                        rel=1e-5)


def test_training_with_cross_entropy_added_learns(tmp_path):
    X, Y = frames(8)
    log = train(X, Y, tmp_path, TINY, TrainConfig(epochs=12, lr=0.05, ce_weight=1.0),
                val_images=X, val_masks=Y, progress=False)
    assert log[-1]["loss"] < 0.6 * log[0]["loss"] and log[-1]["val_iou"] > 0.6
    # without validation the best epoch is the lowest loss, which the cross-entropy can put
    # above 1: the first epoch is saved all the same
    log = train(X, Y, tmp_path / "noval", TINY, TrainConfig(epochs=1, ce_weight=5.0),
                progress=False)
    assert log[0]["loss"] > 1.0 and (tmp_path / "noval" / "best.pt").is_file()
    with pytest.raises(ValueError, match="ce_weight"):
        train(X, Y, tmp_path / "bad", TINY, TrainConfig(epochs=1, ce_weight=-1.0),
              progress=False)


def test_small_tool_parts_weigh_more_in_the_cross_entropy():
    """The pixels of a tool part below the area share (a jaw's end at the rim) get the
    weight, those of a large part and the background 1; the same parts at twice the
    resolution (scale-free); the weighted cross-entropy's gradient on a small part's pixel is
    the weight times a large part's."""
    m = np.zeros((2, 64, 64), bool)
    m[0, 10:40, 10:40] = True  # 900 px: large
    m[0, 0:2, 60:63] = True  # 6 px at the edge: small
    m[1, 5:7, 5:7] = True
    w = small_part_weights(m, fraction=0.005, weight=10.0)
    assert w.dtype == np.float32 and w.shape == m.shape
    assert (w[0][m[0]] == 10.0).sum() == 6 and w[0, 20, 20] == 1.0 and w[0, 50, 5] == 1.0
    assert (w[1] == 10.0).sum() == 4
    big = np.repeat(np.repeat(m, 2, axis=1), 2, axis=2)
    assert ((small_part_weights(big, 0.005, 10.0) == 10.0).sum() == 4 * (w == 10.0).sum())
    with pytest.raises(ValueError, match=r"\(N, H, W\)"):
        small_part_weights(m[0])
    t = torch.from_numpy(m[:1].astype(np.int64))
    logits = torch.zeros(1, 2, 64, 64, requires_grad=True)
    cross_entropy_loss(logits, t, torch.from_numpy(w[:1])).backward()
    g = logits.grad[0, 1]
    assert g[0, 61].item() == pytest.approx(10.0 * g[20, 20].item(), rel=1e-5)
    with pytest.raises(ValueError, match="weight"):
        cross_entropy_loss(logits, t, torch.ones(1, 32, 32))


def test_weighting_small_parts_teaches_a_part_the_plain_loss_leaves_out(tmp_path):
    """Frames whose only dark-grey tool is a 3x3 px part at the left or right edge (the rest
    of the tool bright): trained alike, the model with the small parts weighted gives those
    pixels a tool probability near 1 (0.99 measured), the one without near 0 (2e-4)."""
    rng = np.random.default_rng(3)
    X, Y = frames(12)
    for img, mask in zip(X, Y, strict=True):
        r, c = int(rng.integers(10, 50)), int(rng.integers(0, 2)) * 61
        img[:, r:r + 3, c:c + 3] = np.array([0.35, 0.35, 0.38], np.float32)[:, None, None]
        mask[r:r + 3, c:c + 3] = 1
    small = small_part_weights(Y.astype(bool), 0.005, 2.0) > 1
    assert small.sum() >= 6 * 9  # most of them (one may touch the tool)
    probs = {}
    for weight in (1.0, 30.0):
        train(X, Y, tmp_path / str(weight), TINY,
              TrainConfig(epochs=20, lr=0.05, ce_weight=1.0, small_part_weight=weight,
                          seed=1), progress=False)
        seg = Segmenter.load(tmp_path / str(weight) / "best.pt")
        with torch.no_grad():
            p = torch.softmax(seg.model.eval()(torch.from_numpy(X)), dim=1)[:, 1].numpy()
        probs[weight] = float(np.median(p[small]))
    assert probs[30.0] > 0.8 and probs[1.0] < 0.2, probs
    with pytest.raises(ValueError, match="needs ce_weight"):
        train(X, Y, tmp_path / "bad", TINY, TrainConfig(epochs=1, small_part_weight=5.0),
              progress=False)


def test_weights_files_average_into_one_that_loads(tmp_path, capsys):
    """The average of two files of one config: each floating-point tensor (weights and
    BatchNorm statistics) the mean of the two, the batch counters the first's; it loads and
    segments; a file averaged with itself is that file; other configs, one file and a folder
    as --out are refused by name."""
    from endo_drake.cli import main
    from endo_drake.vision.segmentation import average_weights
    X, Y = frames(4)
    a = Path(save_weights(UNet(TINY), tmp_path / "a.pt"))
    train(X, Y, tmp_path / "b", TINY, TrainConfig(epochs=1, lr=0.05), progress=False,
          init_weights=a)
    b = tmp_path / "b" / "best.pt"
    assert main(["average-weights", str(a), str(b), "--out", str(tmp_path / "ab.pt")]) == 0
    sa, sb = (Segmenter.load(f).model.state_dict() for f in (a, b))
    avg = Segmenter.load(tmp_path / "ab.pt").model.state_dict()
    for k, v in avg.items():
        if v.is_floating_point():
            assert torch.allclose(v, (sa[k] + sb[k]) / 2, atol=1e-6), k
        else:
            assert torch.equal(v, sa[k]), k
    assert any(not torch.equal(sa[k], sb[k]) for k in sa if sa[k].is_floating_point())
    assert torch.load(tmp_path / "ab.pt", weights_only=True)["averaged"] == [str(a), str(b)]
    same = Segmenter.load(average_weights([b, b], tmp_path / "bb.pt")).model.state_dict()
    assert all(torch.allclose(same[k].float(), sb[k].float()) for k in sb)
    assert Segmenter.load(tmp_path / "ab.pt").predict(np.zeros((40, 60, 3), np.uint8)).shape \
        == (40, 60)
    other = save_weights(UNet(UNetConfig("other", 8, 3, input_size=64)), tmp_path / "o.pt")
    with pytest.raises(WeightsError, match="config"):
        average_weights([a, other], tmp_path / "x.pt")
    capsys.readouterr()
    assert main(["average-weights", str(a), "--out", str(tmp_path / "x.pt")]) == 2
    assert "at least two" in capsys.readouterr().err
    assert main(["average-weights", str(a), str(b), "--out", str(tmp_path)]) == 2
    assert "a folder" in capsys.readouterr().err
    # weighted: 2,1 is two thirds of a and one third of b, recorded; bad coefficients refused
    assert main(["average-weights", str(a), str(b), "--coefficients", "2,1", "--out",
                 str(tmp_path / "a2b.pt")]) == 0
    mix = Segmenter.load(tmp_path / "a2b.pt").model.state_dict()
    for k, v in mix.items():
        if v.is_floating_point():
            assert torch.allclose(v, (2 * sa[k] + sb[k]) / 3, atol=1e-6), k
    assert torch.load(tmp_path / "a2b.pt", weights_only=True)["coefficients"] == \
        pytest.approx([2 / 3, 1 / 3])
    for bad in ("1", "1,-1", "1,x", "0,1"):
        capsys.readouterr()
        assert main(["average-weights", str(a), str(b), "--coefficients", bad, "--out",
                     str(tmp_path / "bad.pt")]) == 2
        assert "coefficients" in capsys.readouterr().err, bad


def frames(n, size=64, seed=0):
    """Images of synthetic tools (bright metal on tissue red) and their masks."""
    rng = np.random.default_rng(seed)
    imgs, masks = [], []
    for _ in range(n):
        sc = random_scene(rng, (size, size), n_tools=int(rng.integers(1, 3)))
        img = np.zeros((size, size, 3), np.float32)
        img[...] = (0.6, 0.2, 0.2)
        img[sc.mask > 0] = (0.8, 0.8, 0.85)
        img += rng.normal(0, 0.03, img.shape).astype(np.float32)
        imgs.append(np.clip(img, 0, 1).transpose(2, 0, 1))
        masks.append(sc.mask)
    return np.array(imgs), np.array(masks)


def test_tiny_model_overfits_a_few_frames(tmp_path):
    X, Y = frames(8)
    log = train(X, Y, tmp_path, TINY, TrainConfig(epochs=12, lr=0.05, halve_every=10),
                val_images=X, val_masks=Y, progress=False)
    assert log[-1]["loss"] < 0.6 * log[0]["loss"]
    assert log[-1]["val_iou"] > 0.6
    for name in ("best.pt", "last.pt", "log.csv", "log.json", "loss.png"):
        assert (tmp_path / name).is_file()
    more = train(X, Y, tmp_path, TINY, TrainConfig(epochs=14, lr=0.05), resume=True,
                 progress=False)
    assert [r["epoch"] for r in more] == list(range(1, 15))
    # Fine-tuning from the trained weights starts where they left off.
    tuned = train(X, Y, tmp_path / "tuned", TINY, TrainConfig(epochs=1, lr=1e-4),
                  progress=False, init_weights=tmp_path / "best.pt")
    assert tuned[0]["loss"] < 0.8 * log[0]["loss"]
    with pytest.raises(ValueError, match="config"):
        train(X, Y, tmp_path / "bad", UNetConfig("other", 8, 3, input_size=64),
              TrainConfig(epochs=1), progress=False, init_weights=tmp_path / "best.pt")


def test_training_on_8_bit_images_equals_training_on_floats(tmp_path):
    """The CLI keeps data sets in uint8 (a quarter of the memory); each batch is scaled."""
    X, Y = frames(4)
    X8 = np.rint(X * 255.0).astype(np.uint8)
    cfg = TrainConfig(epochs=2, lr=0.05)
    floats = train(X8 / np.float32(255.0), Y, tmp_path / "f", TINY, cfg, val_images=X8 / 255.0,
                   val_masks=Y, progress=False)
    eight = train(X8, Y.astype(bool), tmp_path / "u8", TINY, cfg, val_images=X8, val_masks=Y,
                  progress=False)
    for a, b in zip(floats, eight, strict=True):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-5)
        assert a["val_iou"] == pytest.approx(b["val_iou"], rel=1e-5)


def test_training_towards_coverage_masks(tmp_path):
    """soft_masks: masks are each pixel's tool share 0..255. All-or-nothing coverage trains
    exactly as the 0/1 masks do; blurred edges train too; coverage without the flag is an
    error, not a mask of 255 classes."""
    X, Y = frames(8)
    cfg = TrainConfig(epochs=2, lr=0.05)
    hard = train(X, Y, tmp_path / "h", TINY, cfg, val_images=X, val_masks=Y, progress=False)
    full = train(X, (Y * 255).astype(np.uint8), tmp_path / "s", TINY,
                 dataclasses.replace(cfg, soft_masks=True), val_images=X, val_masks=Y,
                 progress=False)
    for a, b in zip(hard, full, strict=True):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-5)
        assert a["val_iou"] == pytest.approx(b["val_iou"], rel=1e-5)
    edges = np.stack([cv2.blur((m * 255).astype(np.uint8), (3, 3)) for m in Y])
    assert ((edges > 0) & (edges < 255)).any()
    log = train(X, edges, tmp_path / "e", TINY, TrainConfig(epochs=12, lr=0.05, soft_masks=True),
                val_images=X, val_masks=Y, progress=False)
    assert log[-1]["loss"] < 0.6 * log[0]["loss"] and log[-1]["val_iou"] > 0.6
    with pytest.raises(ValueError, match="soft_masks"):
        train(X, edges, tmp_path / "x", TINY, cfg, progress=False)
    with pytest.raises(ValueError, match="validation masks"):
        train(X, Y, tmp_path / "v", TINY, cfg, val_images=X, val_masks=edges, progress=False)


def test_deepen_places_a_trained_model_in_one_with_more_levels(tmp_path):
    deeper = UNetConfig("tiny", 4, 4, input_size=64)
    torch.manual_seed(1)
    source = UNet(TINY)
    state = deepen(source.state_dict(), TINY, deeper)
    model = UNet(deeper)
    model.load_state_dict(state)
    src = source.state_dict()
    for key in ("down.0.0.weight", "down.2.3.bias", "down.1.2.running_var", "head.weight"):
        assert torch.equal(state[key], src[key])
    for key in ("weight", "bias"):  # the decoder shifts down by the new level
        assert torch.equal(state[f"up.1.{key}"], src[f"up.0.{key}"])
        assert torch.equal(state[f"merge.2.0.{key}"], src[f"merge.1.0.{key}"])
    assert "down.3.0.weight" not in src and state["down.3.0.weight"].shape[0] == 32
    assert model(torch.rand(1, 3, 64, 64)).shape == (1, 2, 64, 64)
    with pytest.raises(ValueError, match="cannot deepen"):
        deepen(src, TINY, UNetConfig("tiny", 8, 4, input_size=64))
    # train() fine-tunes a deeper model of the same config from the shallower weights
    X, Y = frames(4)
    path = save_weights(source, tmp_path / "shallow.pt")
    log = train(X, Y, tmp_path / "deep", deeper, TrainConfig(epochs=1), progress=False,
                init_weights=path)
    assert len(log) == 1 and Segmenter.load(tmp_path / "deep" / "best.pt").model.config == deeper


def test_one_full_res_convolution_thins_the_two_outer_blocks_only(tmp_path):
    """full_res_convs=1: one 3x3 convolution in the first encoder block and the last decoder
    block, two in the others; it fuses as the two-convolution model does, and a trained file
    with two starts it (its other layers copied) through train(init_weights=...)."""
    thin_cfg = dataclasses.replace(TINY, full_res_convs=1)
    model = UNet(thin_cfg)
    convs = [sum(isinstance(m, torch.nn.Conv2d) for m in b) for b in (*model.down, *model.merge)]
    assert convs == [1, 2, 2, 2, 1]

    def full_res_weights(m: UNet) -> int:
        return sum(b[i].weight.numel() for b in (m.down[0], m.merge[-1]) for i in (0, 3)
                   if len(b) > i)
    # the two 4 -> 4 channel 3x3 convolutions at full resolution are gone
    assert full_res_weights(UNet(TINY)) - full_res_weights(model) == 2 * 4 * 4 * 9
    x = torch.rand(2, 3, 64, 64)
    assert model(x).shape == (2, 2, 64, 64)
    with pytest.raises(ValueError, match="full_res_convs"):
        UNetConfig("tiny", 4, 3, input_size=64, full_res_convs=3)
    bn_relu = UNet(dataclasses.replace(thin_cfg, block="bn_relu")).eval()
    with torch.no_grad():
        for m in bn_relu.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
        assert torch.allclose(fused_for_inference(bn_relu)(x), bn_relu(x), atol=1e-5)
    torch.manual_seed(3)
    source = UNet(TINY)
    state = thin_full_res(source.state_dict(), TINY, thin_cfg)
    src = source.state_dict()
    assert all(torch.equal(v, src[k]) for k, v in state.items())
    assert "down.0.3.weight" in src and "down.0.3.weight" not in state
    assert torch.equal(state["merge.0.3.weight"], src["merge.0.3.weight"])  # not full-res
    assert "merge.1.3.weight" not in state
    with pytest.raises(ValueError, match="cannot thin"):
        thin_full_res(src, TINY, dataclasses.replace(thin_cfg, levels=4))
    X, Y = frames(4)
    path = save_weights(source.eval(), tmp_path / "two.pt")
    train(X, Y, tmp_path / "thin", thin_cfg, TrainConfig(epochs=1), progress=False,
          init_weights=path)
    tuned = Segmenter.load(tmp_path / "thin" / "best.pt").model
    assert tuned.config == thin_cfg and len(tuned.down[0]) == 3


def test_widen_keeps_the_function_and_the_new_channels_learn(tmp_path):
    """A trained model widened (more channels in every level, context included) computes the
    same logits in eval and train mode; its new channels then change it by training."""
    src_cfg = dataclasses.replace(TINY, context_bins=(1, 2))
    wide_cfg = dataclasses.replace(src_cfg, base_channels=6)
    torch.manual_seed(2)
    source = UNet(src_cfg)
    with torch.no_grad():  # trained-looking BN statistics and a context in use
        for m in source.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.3, 0.3)
        source.context.fuse.weight.normal_(0.0, 0.1)
    wide = UNet(wide_cfg)
    wide.load_state_dict(widen(source.state_dict(), src_cfg, wide_cfg))
    x = torch.rand(2, 3, 64, 64)
    for mode in (False, True):
        source.train(mode)
        wide.train(mode)
        assert torch.allclose(source(x), wide(x), atol=1e-5)
    assert wide.down[1][0].weight.shape == (12, 6, 3, 3)
    with pytest.raises(ValueError, match="cannot widen"):
        widen(source.state_dict(), src_cfg, dataclasses.replace(wide_cfg, levels=4))
    X, Y = frames(4)
    path = save_weights(source.eval(), tmp_path / "narrow.pt")
    train(X, Y, tmp_path / "wide", wide_cfg, TrainConfig(epochs=2, lr=0.01, optimizer="adam"),
          progress=False, init_weights=path)
    tuned = Segmenter.load(tmp_path / "wide" / "best.pt").model
    assert tuned.config == wide_cfg
    assert tuned.head.weight[:, 4:].abs().sum() > 0  # the new channels are in use


def test_bottleneck_blocks_start_as_the_identity_and_learn(tmp_path):
    """Residual blocks added at the bottleneck of a trained model keep its logits (eval and
    train mode); fine-tuning then uses them; fewer blocks than the source's is refused."""
    src_cfg = dataclasses.replace(TINY, context_bins=(1, 2))
    cfg = dataclasses.replace(src_cfg, bottleneck_blocks=2)
    torch.manual_seed(3)
    source = UNet(src_cfg)
    with torch.no_grad():
        source.context.fuse.weight.normal_(0.0, 0.1)
    model = UNet(cfg)
    model.load_state_dict(deepen(source.state_dict(), src_cfg, cfg))
    assert [b.body[0].dilation for b in model.residual] == [(1, 1), (2, 2)]
    x = torch.rand(2, 3, 64, 64)
    for mode in (False, True):
        source.train(mode)
        model.train(mode)
        assert torch.allclose(source(x), model(x), atol=1e-5)
    with pytest.raises(ValueError, match="fewer residual blocks"):
        deepen(model.state_dict(), cfg, src_cfg)
    with pytest.raises(ValueError, match="bottleneck_blocks"):
        UNetConfig("tiny", 4, 3, bottleneck_blocks=-1)
    X, Y = frames(4)
    train(X, Y, tmp_path / "blocks", cfg, TrainConfig(epochs=2, lr=0.01, optimizer="adam"),
          progress=False, init_weights=save_weights(source.eval(), tmp_path / "plain.pt"))
    tuned = Segmenter.load(tmp_path / "blocks" / "best.pt").model
    assert tuned.config == cfg
    assert all(b.body[3].weight.abs().sum() > 0 for b in tuned.residual)  # in use


def test_dead_channels_are_found_and_revived_keeping_the_function(tmp_path):
    """A first-layer ReLU that never fires (BN variance ~0) is found; reviving it keeps the
    logits away from the border, gives the channel a filter that fires on part of an image,
    and training then uses it; revive without a model to start from is refused."""
    torch.manual_seed(4)
    model = UNet(TINY)
    with torch.no_grad():
        model.down[0][0].bias[1] = -100.0  # never fires on images in [0, 1]
        bn = model.down[0][2]
        bn.running_mean[1], bn.running_var[1], bn.bias[1] = 0.0, 1e-30, 0.7
    model.eval()
    assert dead_channels(model) == {"down.0.2": [1]}
    dead = save_weights(model, tmp_path / "dead.pt")
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        before = model(x)
        assert revive_dead_channels(model) == ["down.0.2:1"]
        after = model(x)
        inner = (slice(None), slice(None), slice(26, 38), slice(26, 38))
        assert torch.allclose(before[inner], after[inner], atol=1e-5)
        firing = (model.down[0][0](x)[:, 1] > 0).float().mean()
    assert 0.1 < firing < 0.9
    assert not model.down[0][3].weight[:, 1].any() and dead_channels(model) == {}
    X, Y = frames(4)  # train() revives the file's dead channel, then trains
    train(X, Y, tmp_path / "r", TINY, TrainConfig(epochs=2, lr=0.01, optimizer="adam",
                                                  revive=True),
          progress=False, init_weights=dead)
    tuned = Segmenter.load(tmp_path / "r" / "best.pt").model
    assert dead_channels(tuned) == {}  # without revive, channel 1 stays dead
    assert tuned.down[0][3].weight[:, 1].abs().sum() > 0  # and it is in use
    with pytest.raises(ValueError, match="revive needs init_weights"):
        train(X, Y, tmp_path / "n", TINY, TrainConfig(epochs=1, revive=True), progress=False)


def test_bottleneck_context_starts_as_the_identity_and_sees_the_whole_image(tmp_path):
    ctx = dataclasses.replace(TINY, context_bins=(1, 2))
    torch.manual_seed(2)
    source = UNet(TINY).eval()
    model = UNet(ctx).eval()
    model.load_state_dict(deepen(source.state_dict(), TINY, ctx))
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        assert torch.allclose(model(x), source(x), atol=1e-6)  # zero-initialized fuse
        # Trained (non-zero fuse), a change in one corner of the bottleneck reaches the
        # opposite one; the 3-level model without context sees about 40 pixels around a pixel.
        torch.nn.init.normal_(model.context.fuse.weight)
        f = torch.rand(1, 16, 16, 16)
        g = f.clone()
        g[..., :2, :2] += 1.0
        assert (model.context(g) - model.context(f))[..., -2:, -2:].abs().amax(dim=1).min() > 1e-3
        y = x.clone()
        y[:, :, :8, :8] = 1.0 - y[:, :, :8, :8]
        far = (slice(None), slice(None), slice(-4, None), slice(-4, None))
        assert torch.equal(source(y)[far], source(x)[far])
    # the config (with its bins) goes through a weights file; train() fine-tunes a model
    # with context from weights without it
    path = save_weights(model, tmp_path / "ctx.pt")
    assert Segmenter.load(path).model.config == ctx
    X, Y = frames(4)
    log = train(X, Y, tmp_path / "tuned", ctx, TrainConfig(epochs=1), progress=False,
                init_weights=save_weights(source, tmp_path / "plain.pt"))
    assert len(log) == 1
    with pytest.raises(ValueError, match="keeps its bins"):
        deepen(model.state_dict(), ctx, dataclasses.replace(ctx, context_bins=(1,)))
    # one level deeper, the context moves to the new bottleneck and starts as the identity
    deeper = dataclasses.replace(ctx, levels=ctx.levels + 1)
    state = deepen(model.state_dict(), ctx, deeper)
    assert torch.equal(state["down.0.0.weight"], model.state_dict()["down.0.0.weight"])
    assert state["context.fuse.weight"].shape[0] == 2 * model.context.fuse.weight.shape[0]
    assert not state["context.fuse.weight"].any()
    log = train(X, Y, tmp_path / "deeper", deeper, TrainConfig(epochs=1), progress=False,
                init_weights=path)
    assert len(log) == 1
    with pytest.raises(ValueError, match="context_bins"):
        UNetConfig("bad", 4, 3, context_bins=(0, 2))


def test_weight_average_is_kept_validated_saved_and_resumed(tmp_path):
    from endo_drake.vision.train import _WeightAverage
    torch.manual_seed(3)
    a, b = UNet(TINY), UNet(TINY)
    b.down[0][2].running_mean.fill_(2.0)
    b.down[0][2].num_batches_tracked.fill_(7)
    avg = _WeightAverage(a, 0.75)
    avg.update(b)
    got = avg.model.state_dict()
    for key, va in a.state_dict().items():
        vb = b.state_dict()[key]
        want = 0.75 * va + 0.25 * vb if va.is_floating_point() else vb
        assert torch.allclose(got[key], want), key
    assert not next(avg.model.parameters()).requires_grad
    X, Y = frames(6)
    cfg = TrainConfig(epochs=1, lr=0.05, ema_decay=0.9)
    log = train(X, Y, tmp_path, TINY, cfg, val_images=X, val_masks=Y, progress=False)
    state = torch.load(tmp_path / "last.pt", weights_only=False)
    saved = Segmenter.load(tmp_path / "best.pt").model.state_dict()
    # best.pt (the first epoch's is always the best so far) is the average, not the weights
    assert all(torch.equal(saved[k], v) for k, v in state["ema"].items())
    assert not torch.equal(state["ema"]["head.weight"], state["model"]["head.weight"])
    more = train(X, Y, tmp_path, TINY, dataclasses.replace(cfg, epochs=3), val_images=X,
                 val_masks=Y, resume=True, progress=False)
    assert [r["epoch"] for r in more] == [1, 2, 3] and more[:1] == log
    resumed = torch.load(tmp_path / "last.pt", weights_only=False)["ema"]
    assert not torch.equal(resumed["head.weight"], state["ema"]["head.weight"])
    with pytest.raises(ValueError, match="ema_decay"):
        train(X, Y, tmp_path / "bad", TINY, TrainConfig(epochs=1, ema_decay=1.0),
              progress=False)


def test_weights_round_trip_and_prediction_size(tmp_path):
    model = UNet(TINY)
    path = save_weights(model, tmp_path / "w.pt")
    seg = Segmenter.load(path)
    img = np.zeros((120, 200, 3), np.uint8)
    cv2.circle(img, (100, 60), 55, (60, 60, 180), -1)
    mask = seg.predict(img)
    assert mask.shape == (120, 200) and mask.dtype == bool
    assert not mask[0, 0]  # outside the content area


def test_missing_truncated_and_foreign_weights_are_clear_errors(tmp_path):
    with pytest.raises(WeightsError, match="no such weights file"):
        Segmenter.load(tmp_path / "none.pt")
    path = save_weights(UNet(TINY), tmp_path / "w.pt")
    data = path.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(WeightsError, match="truncated or corrupt"):
        Segmenter.load(tmp_path / "cut.pt")
    torch.save({"something": 1}, tmp_path / "other.pt")
    with pytest.raises(WeightsError, match="not an endo-drake"):
        Segmenter.load(tmp_path / "other.pt")


def test_diverged_or_impossible_weights_are_refused(tmp_path):
    """Issue 29, item 6: a file with NaN weights or an input size of 0 loaded, and the loop
    then ran blind with exit code 0."""
    model = UNet(TINY)
    with torch.no_grad():
        next(model.parameters()).fill_(float("nan"))
    save_weights(model, tmp_path / "nan.pt")
    with pytest.raises(WeightsError, match="non-finite values"):
        Segmenter.load(tmp_path / "nan.pt")
    path = save_weights(UNet(TINY), tmp_path / "zero.pt")
    data = torch.load(path, weights_only=True)
    data["config"]["input_size"] = 0
    torch.save(data, path)
    with pytest.raises(WeightsError, match="input_size must be a multiple"):
        Segmenter.load(path)


def test_frames_that_are_not_8_bit_bgr_are_refused(tmp_path):
    """Issue 29, item 6: float and 16-bit frames gave a silently wrong mask, int8 and bool
    a raw cv2.error."""
    seg = Segmenter.load(save_weights(UNet(TINY), tmp_path / "w.pt"))
    for frame in (np.zeros((60, 80, 3), np.float32), np.zeros((60, 80, 3), np.uint16),
                  np.zeros((60, 80, 3), np.int8), np.zeros((60, 80, 3), bool)):
        with pytest.raises(ValueError, match=f"expected 8-bit BGR \\(uint8\\), got {frame.dtype}"):
            seg.predict(frame)
    with pytest.raises(ValueError, match="expected a BGR image"):
        seg.predict(np.zeros((60, 80), np.uint8))
    size = seg.model.config.input_size
    with pytest.raises(ValueError, match="got float64"):
        seg.probabilities_square(np.zeros((size, size, 3)))


def test_shipped_weights_segment_a_rendered_frame_of_the_default_scene():
    from pydrake.systems.analysis import Simulator

    from endo_drake.scenario import load_scenario
    from endo_drake.stations.sim import MakeSimStation, body_labels, fix_inputs
    seg = Segmenter.load()  # models/unet_compact.pt, committed
    # the candidates (models/README.md): with context, with context and 5 levels, that
    # fine-tuned on the closed loop's own look, that with the augmentation's zoom, and that
    # with one convolution in each full-resolution block
    candidates = [Segmenter.load(MODELS_DIR / f) for f in (
        "unet_compact_context.pt", "unet_compact5_context.pt", "training/compact5_loop/best.pt",
        "training/compact5_zoom/best.pt", "training/compact5_thin/best.pt")]
    assert not seg.model.config.context_bins
    assert [(c.model.config.levels, bool(c.model.config.context_bins)) for c in candidates] == [
        (4, True), (5, True), (5, True), (5, True), (5, True)]
    assert [c.model.config.full_res_convs for c in candidates] == [2, 2, 2, 2, 1]
    station = MakeSimStation(load_scenario("default", overrides={"surgeon.enabled": False}))
    sim = Simulator(station)
    ctx = sim.get_mutable_context()
    fix_inputs(station, ctx)
    sim.AdvanceTo(0.0)
    image = cv2.cvtColor(station.GetOutputPort("left_image").Eval(ctx).data[..., :3],
                         cv2.COLOR_RGB2BGR)
    labels = station.GetOutputPort("left_label_image").Eval(ctx).data[..., 0]
    names = body_labels(station.GetSubsystemByName("plant"))
    truth = np.isin(labels, [v for v, n in names.items() if "_grasper/" in n])
    pred = seg.predict(image)
    assert pred.shape == truth.shape and truth.sum() > 500
    # 0.79 measured with the shafts dark (0.78 for the earlier weights, trained on light
    # metal shafts, which scored 0.8+ on those): the misses are the thin shafts' edges in the
    # dark rim
    assert (pred & truth).sum() / (pred | truth).sum() >= 0.75
    for candidate in candidates:  # 0.859, 0.902, 0.884, 0.916 and 0.873 measured
        pred = candidate.predict(image)
        assert (pred & truth).sum() / (pred | truth).sum() >= 0.75


def test_online_augmentation_moves_image_and_mask_together_and_keeps_the_disc():
    from endo_drake.vision.augmentation import Augmentation, augment_batch
    X, Y = frames(6)
    yy, xx = np.mgrid[:64, :64]
    disc = torch.from_numpy((xx - 31.5) ** 2 + (yy - 31.5) ** 2 <= 30.0 ** 2)
    x = torch.from_numpy(X) * disc
    y = torch.from_numpy(Y).long() * disc
    geometric = Augmentation(brightness=(1, 1), contrast=(1, 1), gamma=(1, 1),
                             saturation=(1, 1), grey_share=0.0, max_hue=0.0)
    xa, ya = augment_batch(x, y, np.random.default_rng(3), geometric)
    assert xa.shape == x.shape and ya.shape == y.shape and ya.dtype == y.dtype
    assert not torch.equal(ya, y)  # the masks did move
    # The tool pixels (bright grey) are where the moved mask says, the tissue (red) elsewhere.
    grey = (xa.amax(dim=1) - xa.amin(dim=1)) < 0.5 * xa.amax(dim=1)
    lit = xa.amax(dim=1) > 0.05
    agree = ((grey & lit) == (ya > 0))[lit]
    assert agree.float().mean() > 0.95
    # Without zoom, a rotation about the centre keeps the black surround black.
    xr, _ = augment_batch(x, y, np.random.default_rng(4), Augmentation(zoom_share=0.0))
    outside = torch.from_numpy((xx - 31.5) ** 2 + (yy - 31.5) ** 2 > 31.5 ** 2)
    assert xr[:, :, outside].max() == 0.0 and xr[:, :, ~disc].max() < xr.max()
    # Deterministic for a generator's state; photometry alone leaves the masks alone.
    again, _ = augment_batch(x, y, np.random.default_rng(3), geometric)
    assert torch.equal(again, xa)
    changed, same = augment_batch(x, y, np.random.default_rng(5),
                                  Augmentation(max_rotation=0.0, zoom_share=0.0))
    assert torch.equal(same, y) and (changed - x).abs().mean() > 0.01
    with pytest.raises(ValueError, match="masks"):
        augment_batch(x, y[:, :32], np.random.default_rng(0))
    # geometric_only() is that geometry: the same draws, no photometry
    same_geometry, _ = augment_batch(x, y, np.random.default_rng(3),
                                     Augmentation().geometric_only())
    assert torch.equal(same_geometry, xa)


def test_the_zoom_range_makes_the_scene_larger():
    """Augmentation(zoom_share, max_zoom): every frame zoomed in (share 1) by up to 2.5
    makes a pattern of stripes coarser; share 0 leaves it as it was; bad ranges are refused."""
    from endo_drake.vision.augmentation import Augmentation, augment_batch
    n, size = 16, 64
    stripes = torch.from_numpy(np.tile((np.arange(size) // 4) % 2, (n, size, 1))).long()
    x = stripes[:, None].float().expand(n, 3, size, size).contiguous()
    def edges(masks):  # 0/1 changes along the rows, per frame
        return (masks[:, :, 1:] != masks[:, :, :-1]).sum(dim=(1, 2)).float()
    still = Augmentation(zoom_share=0.0, max_rotation=0.0).geometric_only()
    _, y0 = augment_batch(x, stripes, np.random.default_rng(1), still)
    assert torch.equal(y0, stripes)
    zoom = Augmentation(zoom_share=1.0, max_zoom=2.5, max_rotation=0.0).geometric_only()
    _, y1 = augment_batch(x, stripes, np.random.default_rng(1), zoom)
    assert (edges(y1) <= edges(stripes)).all() and edges(y1).mean() < 0.75 * edges(stripes).mean()
    for bad, match in (({"zoom_share": 1.5}, "zoom_share"), ({"max_zoom": 0.9}, "max_zoom"),
                       ({"max_rotation": -1.0}, "max_rotation")):
        with pytest.raises(ValueError, match=match):
            Augmentation(**bad)


def test_tool_recolouring_changes_tool_pixels_only_and_sometimes_a_part_of_them():
    """recolour_tools: in every frame with a tool (share 1) its pixels get another colour;
    the background and the masks are unchanged; a part (jaws) recoloured leaves the rest of
    the tool as it was; deterministic for a generator's state; share 0 changes nothing."""
    from endo_drake.vision.augmentation import ToolRecolour, recolour_tools
    X, Y = frames(8, size=96)
    x, y = torch.from_numpy(X), torch.from_numpy(Y).long()
    out = recolour_tools(x, y, np.random.default_rng(3), ToolRecolour(share=1.0, part_share=0.5))
    tool = (y > 0)[:, None].expand_as(x)
    assert out.shape == x.shape and torch.equal(out[~tool], x[~tool].float())
    changed = (out - x).abs().amax(dim=1) > 0.02  # (N, S, S)
    with_tools = (y > 0).any(dim=(1, 2))
    assert bool(changed.any(dim=(1, 2))[with_tools].all())
    # a part only: some frames keep most of their tool pixels as they were
    share_changed = (changed & (y > 0)).sum(dim=(1, 2)) / (y > 0).sum(dim=(1, 2)).clamp(min=1)
    assert (share_changed[with_tools] < 0.5).any() and (share_changed[with_tools] > 0.8).any()
    again = recolour_tools(x, y, np.random.default_rng(3), ToolRecolour(share=1.0, part_share=0.5))
    assert torch.equal(again, out)
    assert torch.equal(recolour_tools(x, y, np.random.default_rng(3), ToolRecolour(share=0.0)),
                       x.float())
    with pytest.raises(ValueError, match="masks"):
        recolour_tools(x, y[:, :32], np.random.default_rng(0))
    with pytest.raises(ValueError, match="tool_recolour"):
        train(X, Y, Path("unused"), TINY, TrainConfig(epochs=1, tool_recolour=-0.1),
              progress=False)
    with pytest.raises(ValueError, match="ToolRecolour"):
        ToolRecolour(factor=(0.0, 1.0))


def test_training_with_tool_recolouring_sees_other_batches(tmp_path):
    """train(tool_recolour=...) recolours the batches it learns from: the same seed with and
    without it ends at different weights, and the CLI passes --tool-recolour on."""
    from endo_drake.cli import build_parser
    X, Y = frames(8)
    losses = []
    for share in (0.0, 1.0):
        log = train(X, Y, tmp_path / f"r{share}", TINY,
                    TrainConfig(epochs=1, batch=4, seed=0, tool_recolour=share),
                    progress=False)
        losses.append(log[-1]["loss"])
    assert losses[0] != losses[1]
    args = build_parser().parse_args(["train", "--data", "x", "--tool-recolour", "0.5"])
    assert args.tool_recolour == 0.5


def test_distractors_paint_pale_tissue_on_the_background_only():
    """add_distractors: bright, low-saturation patches where the mask is 0 inside the disc;
    tool pixels, the black surround and the masks stay as they are; deterministic for a
    generator's state; share 0 changes nothing."""
    from endo_drake.vision.augmentation import Distractors, add_distractors
    X, Y = frames(6, size=96)
    yy, xx = np.mgrid[:96, :96]
    disc = torch.from_numpy((xx - 47.5) ** 2 + (yy - 47.5) ** 2 <= 45.0 ** 2)
    x = torch.from_numpy(X) * disc
    y = torch.from_numpy(Y).long() * disc
    out = add_distractors(x, y, np.random.default_rng(7), Distractors(share=1.0))
    assert out.shape == x.shape
    tool = (y > 0)[:, None].expand_as(x)
    assert torch.equal(out[tool], x[tool]) and out[:, :, ~disc].max() == 0.0
    changed = (out - x).abs().amax(dim=1) > 0.05  # (N, S, S)
    assert changed.any(dim=(1, 2)).sum() >= 4  # most frames got some (a patch may fall outside)
    assert not (changed & (y > 0)).any()
    # what was painted is pale: bright and far less saturated than the red tissue around it
    painted = out.permute(0, 2, 3, 1)[changed & (out.amax(dim=1) > 0.0)]
    sat = (painted.amax(dim=1) - painted.amin(dim=1)) / painted.amax(dim=1)
    assert painted.amax(dim=1).median() > 0.6 and sat.median() < 0.5
    again = add_distractors(x, y, np.random.default_rng(7), Distractors(share=1.0))
    assert torch.equal(again, out)
    assert torch.equal(add_distractors(x, y, np.random.default_rng(7), Distractors(share=0.0)),
                       x.float())
    with pytest.raises(ValueError, match="masks"):
        add_distractors(x, y[:, :32], np.random.default_rng(0))
    with pytest.raises(ValueError, match="share of the frames"):
        train(X, Y, Path("unused"), TINY, TrainConfig(epochs=1, distractors=1.5),
              progress=False)


def test_surfaces_repaint_the_background_in_many_colours_and_keep_the_tools():
    """repaint_surfaces: every frame's background inside the disc is painted anew (share 1),
    in colours that differ from frame to frame; the tools (but for a matte at their edge), the
    black surround and the masks stay; a structured surface keeps the old background's
    structure (a bright board stays apart from the wall), a fresh one does not; with a shadow
    and no shift, the background next to a tool is darker than the same surface without the
    shadow; deterministic for a generator's state; share 0 changes nothing; bad ranges and
    shares are refused."""
    from endo_drake.vision.augmentation import Surfaces, repaint_surfaces
    X, Y = frames(8, size=96)
    yy, xx = np.mgrid[:96, :96]
    disc = torch.from_numpy((xx - 47.5) ** 2 + (yy - 47.5) ** 2 <= 45.0 ** 2)
    board = torch.from_numpy((yy > 60) & (yy < 80)) & disc  # a white board on the wall
    x = torch.from_numpy(X).clone()
    x[:, :, board] = torch.where(torch.from_numpy(Y)[:, None, board] > 0, x[:, :, board], 0.95)
    x = x * disc
    y = torch.from_numpy(Y).long() * disc
    s = Surfaces(share=1.0, shadow_share=0.0)
    out = repaint_surfaces(x, y, np.random.default_rng(5), s)
    inner = torch.from_numpy(np.stack([cv2.erode(m.astype(np.uint8), np.ones((9, 9), np.uint8))
                                       for m in Y]) > 0)[:, None].expand_as(x)
    assert out.shape == x.shape and torch.equal(out[inner], x[inner].float())
    assert out[:, :, ~disc].max() == 0.0
    background = (y == 0) & disc  # (N, S, S)
    changed = ((out - x).abs().amax(dim=1) > 0.03) & background
    assert (changed.sum(dim=(1, 2)) > 0.8 * background.sum(dim=(1, 2))).all()
    means = torch.stack([out[i][:, background[i]].mean(dim=1) for i in range(len(out))])
    assert float(means.std(dim=0).mean()) > 0.08  # the frames' surfaces differ in colour
    assert torch.equal(repaint_surfaces(x, y, np.random.default_rng(5), s), out)
    assert torch.equal(repaint_surfaces(x, y, np.random.default_rng(5), Surfaces(share=0.0)),
                       x.float())

    def board_kept(structure_share: float) -> float:
        """The median over frames of |correlation| of the repainted background's luminance
        with the old one's (the board on the wall)."""
        o = repaint_surfaces(x, y, np.random.default_rng(9), dataclasses.replace(
            s, structure_share=structure_share, grain=0.0)).mean(dim=1)
        old = x.mean(dim=1)
        return float(np.median([abs(np.corrcoef(o[i][background[i]], old[i][background[i]])[0, 1])
                                for i in range(len(o))]))
    assert board_kept(1.0) > 0.95 and board_kept(0.0) < 0.8  # fresh: only the light is kept
    # the shadow: the same draws with the tools' mask (unshifted, blurred) darkening it
    shade = dataclasses.replace(s, shadow_share=1.0, shadow_shift=0.0, shadow_depth=(0.6, 0.6),
                                shadow_blur_px=(3.0, 3.0), grain=0.0)
    lit = repaint_surfaces(x, y, np.random.default_rng(2),
                           dataclasses.replace(shade, shadow_depth=(0.0, 0.0)))
    dark = repaint_surfaces(x, y, np.random.default_rng(2), shade)
    near = torch.from_numpy(np.stack([cv2.dilate(m.astype(np.uint8), np.ones((5, 5), np.uint8))
                                      for m in Y]) > 0) & background
    assert float(dark.sum(dim=1)[near].mean()) < 0.85 * float(lit.sum(dim=1)[near].mean())
    with pytest.raises(ValueError, match="masks"):
        repaint_surfaces(x, y[:, :32], np.random.default_rng(0))
    for bad in ({"share": 1.5}, {"value": (0.9, 0.2)}, {"shadow_blur_px": (-1.0, 2.0)},
                {"grain": -0.1}, {"structure_share": -0.5}, {"edge_px": -1.0}):
        with pytest.raises(ValueError, match="Surfaces"):
            Surfaces(**bad)
    with pytest.raises(ValueError, match="surfaces is a share"):
        TrainConfig(surfaces=2.0)


def test_training_with_surfaces_sees_other_batches(tmp_path):
    """train(surfaces=...) learns from repainted backgrounds: the same seed with and without
    them ends at different losses."""
    X, Y = frames(8)
    losses = [train(X, Y, tmp_path / f"s{share}", TINY,
                    TrainConfig(epochs=1, batch=4, seed=0, surfaces=share),
                    progress=False)[-1]["loss"] for share in (0.0, 1.0)]
    assert losses[0] != losses[1]


def test_training_with_online_augmentation_learns(tmp_path):
    X, Y = frames(8)
    log = train(X, Y, tmp_path, TINY, TrainConfig(epochs=12, lr=0.05, augment=True),
                val_images=X, val_masks=Y, progress=False)
    assert log[-1]["loss"] < 0.8 * log[0]["loss"] and log[-1]["val_iou"] > 0.3


def test_averaged_files_keep_what_their_training_recorded(tmp_path):
    """average_weights merges the sources' trained_on / validated_on (per set, frames in order,
    each once) and keeps a setting every file shares; one that differs is left out."""
    from endo_drake.vision.segmentation import average_weights
    model = UNet(TINY)
    a = save_weights(model, tmp_path / "a.pt", {
        "trained_on": [{"source": "d1", "path": "x/d1", "frames": ["0000", "0001"]}],
        "augmentation": {"max_zoom": 1.6}, "init": None, "loss": {"ce_weight": 0.0}})
    b = save_weights(model, tmp_path / "b.pt", {
        "trained_on": [{"source": "d1", "path": "x/d1", "frames": ["0001", "0002"]},
                       {"source": "d2", "path": "x/d2", "frames": ["0000"]}],
        "augmentation": {"max_zoom": 1.6}, "init": None, "loss": {"ce_weight": 1.0}})
    saved = torch.load(average_weights([a, b], tmp_path / "ab.pt"), weights_only=True)
    assert saved["trained_on"] == [
        {"source": "d1", "path": "x/d1", "frames": ["0000", "0001", "0002"]},
        {"source": "d2", "path": "x/d2", "frames": ["0000"]}]
    assert saved["augmentation"] == {"max_zoom": 1.6} and saved["init"] is None
    assert "loss" not in saved and "validated_on" not in saved
