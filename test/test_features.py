"""FeatureExtractor on the real EfficientNet-Lite0 weights, real SUN3D photos and a real
ResNet-18 checkpoint file written to tmp_path."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from mcloc_ros import features as feat_mod
from mcloc_ros.features import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    LEVELS,
    LITE_MEAN,
    LITE_STD,
    EfficientNetLite0,
    FeatureError,
    FeatureExtractor,
    ResNet18,
    available_backbones,
    efficientnet_lite0_checkpoint_path,
    load_checkpoint,
    load_state_dict_strict,
    register_backbone,
)

SUN3D = Path(__file__).resolve().parents[2] / "shared" / "data" / "sun3d_studyroom"
if not SUN3D.is_dir():
    SUN3D = Path("/work/shared/data/sun3d_studyroom")
needs_sun3d = pytest.mark.skipif(not SUN3D.is_dir(), reason=f"SUN3D photos not found at {SUN3D}")
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")


def _photo(fragment: int, frame: int, size: tuple[int, int] | None = None) -> np.ndarray:
    name = {1: "fragment-1-rgbd-frames", 2: "fragment-2-rgbd-frames"}[fragment]
    im = Image.open(SUN3D / name / f"frame-{frame:06d}.color.png").convert("RGB")
    if size is not None:
        im = im.resize(size, Image.BILINEAR)
    return np.asarray(im).copy()


@pytest.fixture(scope="module")
def fx() -> FeatureExtractor:
    return FeatureExtractor()


@pytest.fixture(scope="module")
def lite0_plain() -> EfficientNetLite0:
    """The network with its BatchNorm layers kept (no folding), weights loaded strictly."""
    net = EfficientNetLite0()
    path = efficientnet_lite0_checkpoint_path()
    load_state_dict_strict(net, load_checkpoint(path), str(path))
    return net.eval()


@pytest.fixture(scope="module")
def photos() -> np.ndarray:
    """(4, 240, 320, 3) uint8: two frames of each SUN3D fragment."""
    if not SUN3D.is_dir():
        pytest.skip(f"SUN3D photos not found at {SUN3D}")
    return np.stack([_photo(1, 940, (320, 240)), _photo(1, 970, (320, 240)),
                     _photo(2, 3170, (320, 240)), _photo(2, 3200, (320, 240))])


def _random_images(n: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, h, w, 3), dtype=np.uint8)


def _normalise_input(images: np.ndarray, mean, std) -> torch.Tensor:
    x = torch.from_numpy(images).permute(0, 3, 1, 2).double()
    x = (x - torch.tensor(mean, dtype=torch.float64).reshape(1, 3, 1, 1)) / torch.tensor(
        std, dtype=torch.float64).reshape(1, 3, 1, 1)
    return x.float()


# --------------------------------------------------------------------------- weights

def test_lite0_checkpoint_keys_and_shapes_match_exactly(lite0_plain: EfficientNetLite0) -> None:
    ckpt = load_checkpoint(efficientnet_lite0_checkpoint_path())
    own = EfficientNetLite0().state_dict()
    assert set(ckpt) == set(own), (sorted(set(ckpt) - set(own))[:5], sorted(set(own) - set(ckpt))[:5])
    assert {k: tuple(v.shape) for k, v in ckpt.items()} == {k: tuple(v.shape) for k, v in own.items()}
    assert len(ckpt) == 296
    assert sum(1 for k in ckpt if k.endswith("_depthwise_conv.weight")) == 16
    # the loaded module holds exactly the checkpoint's values
    loaded = lite0_plain.state_dict()
    for k, v in ckpt.items():
        assert torch.equal(loaded[k], v), k


def test_lite0_classifies_a_study_room_photo_as_furniture(lite0_plain: EfficientNetLite0) -> None:
    """Whole-network sanity: ImageNet top-5 of a SUN3D office photo hits office furniture."""
    if not SUN3D.is_dir():
        pytest.skip("no SUN3D photos")
    img = _photo(1, 935, (320, 240))[None]
    with torch.inference_mode():
        top5 = lite0_plain(_normalise_input(img, LITE_MEAN, LITE_STD)).topk(5).indices[0].tolist()
    # ImageNet classes: 526 desk, 553 file cabinet, 559 folding chair, 765 rocking chair,
    # 423 barber chair, 799 sliding door, 857 throne (chair-like).
    assert set(top5) & {526, 553, 559, 765, 423, 857, 799}, top5


@needs_sun3d
def test_lite_normalisation_matches_bn0_running_stats_best(lite0_plain: EfficientNetLite0) -> None:
    """(x-127)/128 makes the stem statistics of real photos closest to _bn0's running ones."""
    frames = [_photo(1, f) for f in range(935, 985, 10)] + [_photo(2, f) for f in range(3160, 3210, 10)]
    images = np.stack(frames)  # (10, 480, 640, 3)
    rm, rv = lite0_plain._bn0.running_mean, lite0_plain._bn0.running_var
    live = rv > 1e-4  # 4 of the 32 stem channels are dead (zero weights, zero variance)
    assert int(live.sum()) == 28
    candidates = {"lite": (LITE_MEAN, LITE_STD), "imagenet": (IMAGENET_MEAN, IMAGENET_STD),
                  "unit": ((0.0,) * 3, (255.0,) * 3)}
    kl = {}
    for name, (mean, std) in candidates.items():
        with torch.inference_mode():
            y = lite0_plain._conv_stem(_normalise_input(images, mean, std))[:, live]
        m, v = y.mean((0, 2, 3)).double(), y.var((0, 2, 3)).double()
        r_m, r_v = rm[live].double(), rv[live].double()
        kl[name] = float((0.5 * (v / r_v + (m - r_m) ** 2 / r_v - 1 - torch.log(v / r_v))).mean())
    assert kl["lite"] < kl["imagenet"] and kl["lite"] < kl["unit"], kl
    assert kl["lite"] < 0.5 * min(kl["imagenet"], kl["unit"]), kl
    assert EfficientNetLite0.input_mean == LITE_MEAN and EfficientNetLite0.input_std == LITE_STD


# --------------------------------------------------------------------------- outputs

@pytest.mark.parametrize("size", [(320, 240), (160, 120)])
def test_shapes_strides_and_unit_norm(fx: FeatureExtractor, size: tuple[int, int]) -> None:
    w, h = size
    images = _random_images(3, h, w)
    expected = {"coarse": (16, 80), "mid": (8, 40), "fine": (4, 24)}
    for level in LEVELS:
        stride, channels = expected[level]
        assert fx.stride(level) == stride and fx.channels(level) == channels
        f = fx.extract(images, level)
        assert f.dtype == torch.float32 and f.device.type == "cpu"
        assert tuple(f.shape) == (3, channels, math.ceil(h / stride), math.ceil(w / stride))
        torch.testing.assert_close(torch.linalg.vector_norm(f, dim=1), torch.ones(f.shape[:1] + f.shape[2:]),
                                   atol=1e-5, rtol=0)
    assert fx.device == torch.device("cpu") and fx.dtype == torch.float32


def test_matches_unfolded_network_and_full_forward(fx: FeatureExtractor, lite0_plain: EfficientNetLite0,
                                                   photos: np.ndarray) -> None:
    """Folded-BN truncated forward == the plain network's stage outputs inside a full pass."""
    with torch.inference_mode():
        full, logits = lite0_plain.forward_all(_normalise_input(photos, LITE_MEAN, LITE_STD))
    assert logits.shape == (4, 1000)
    for level in LEVELS:
        torch.testing.assert_close(fx.extract(photos, level), F.normalize(full[level], dim=1),
                                   atol=2e-4, rtol=0)
    # the extractor's own network in a full pass gives the same as its truncated pass
    with torch.inference_mode():
        own_full, _ = fx.network.forward_all(_normalise_input(photos, LITE_MEAN, LITE_STD))
    torch.testing.assert_close(fx.extract(photos, "mid"), F.normalize(own_full["mid"], dim=1),
                               atol=1e-5, rtol=0)


def test_truncated_forward_runs_no_later_layer(fx: FeatureExtractor) -> None:
    ran: list[int] = []
    handles = [blk.register_forward_hook(lambda m, i, o, k=k: ran.append(k))
               for k, blk in enumerate(fx.network._blocks)]
    try:
        for level, last in (("fine", 2), ("mid", 4), ("coarse", 7)):
            ran.clear()
            fx.extract(_random_images(1, 64, 64), level)
            assert ran == list(range(last + 1)), (level, ran)
    finally:
        for h in handles:
            h.remove()


def test_deterministic_and_batch_independent(fx: FeatureExtractor) -> None:
    images = _random_images(7, 120, 160, seed=3)
    a = fx.extract(images, "mid")
    assert torch.equal(a, fx.extract(images, "mid"))
    chunked = FeatureExtractor(max_batch=3).extract(images, "mid")
    torch.testing.assert_close(chunked, a, atol=1e-5, rtol=0)
    torch.testing.assert_close(fx.extract(images[4], "mid"), a[4:5], atol=1e-5, rtol=0)


def test_forward_passes_follow_the_pixel_budget(fx: FeatureExtractor) -> None:
    # The CPU default keeps a pass near CPU_BATCH_PIXELS input pixels (the activations stay in
    # the caches); the features are those of one pass over the whole call.
    assert fx.max_batch_pixels == feat_mod.CPU_BATCH_PIXELS
    assert fx.batch_size(120, 160) == feat_mod.CPU_BATCH_PIXELS // (120 * 160)
    assert fx.batch_size(240, 320) == max(1, feat_mod.CPU_BATCH_PIXELS // (240 * 320))
    assert fx.batch_size(2000, 2000) == 1
    images = _random_images(13, 120, 160, seed=11)
    budgeted = FeatureExtractor(max_batch_pixels=3 * 120 * 160)
    unlimited = FeatureExtractor(max_batch_pixels=0)
    assert unlimited.batch_size(120, 160) == unlimited.max_batch == 64
    passes: list[int] = []
    stem = budgeted.network._conv_stem  # the first layer: called once a pass
    hook = stem.register_forward_pre_hook(lambda _m, args: passes.append(args[0].shape[0]))
    try:
        got = budgeted.extract_levels(images, ("coarse", "mid"))
    finally:
        hook.remove()
    assert passes == [3, 3, 3, 3, 1]
    ref = unlimited.extract_levels(images, ("coarse", "mid"))
    for level in ("coarse", "mid"):
        torch.testing.assert_close(got[level], ref[level], atol=1e-5, rtol=0)


def test_input_forms_agree(fx: FeatureExtractor) -> None:
    big = _random_images(2, 140, 180, seed=5)
    view = big[:, 10:130, 7:167]                      # non-contiguous crop, (2, 120, 160, 3)
    ref = fx.extract(np.ascontiguousarray(view), "fine")
    torch.testing.assert_close(fx.extract(view, "fine"), ref, atol=1e-6, rtol=0)
    torch.testing.assert_close(fx.extract(torch.from_numpy(big)[:, 10:130, 7:167], "fine"), ref,
                               atol=1e-6, rtol=0)
    frozen = np.ascontiguousarray(view)
    frozen.flags.writeable = False
    torch.testing.assert_close(fx.extract(frozen, "fine"), ref, atol=1e-6, rtol=0)
    flipped = np.ascontiguousarray(view[:, :, ::-1])[:, :, ::-1]   # negative strides
    torch.testing.assert_close(fx.extract(flipped, "fine"), ref, atol=1e-6, rtol=0)
    assert np.array_equal(view, big[:, 10:130, 7:167])              # input left untouched


@needs_sun3d
def test_features_are_meaningful_on_real_photos(fx: FeatureExtractor) -> None:
    """Paper eq. 2 distance: grows with the shift of a crop, stays below another scene's."""
    a = _photo(1, 950, (336, 252))
    other = _photo(2, 3180, (336, 252))[:240, :320]
    query = a[:240, :320]
    shifts = [(0, 0), (1, 2), (2, 4), (4, 8)]          # (dy, dx) px at 320x240
    ratio = {}
    for level in LEVELS:
        fq = fx.extract(query, level)

        def dist(img: np.ndarray) -> float:
            return float(((fq - fx.extract(img, level)) ** 2).sum(1).mean())

        d_shift = [dist(a[dy:dy + 240, dx:dx + 320]) for dy, dx in shifts]
        d_other = dist(other)
        assert d_shift[0] < 1e-10
        assert all(x < y for x, y in zip(d_shift, d_shift[1:])), (level, d_shift)
        assert d_shift[-1] < d_other, (level, d_shift, d_other)
        ratio[level] = d_shift[-1] / d_other
    # deeper levels have the wider basin: an 8 px shift costs them less, relative to a miss
    assert ratio["coarse"] < ratio["mid"] < ratio["fine"], ratio


# --------------------------------------------------------------------------- resnet18

def _resnet_checkpoint(path: Path, seed: int = 0) -> dict[str, torch.Tensor]:
    """A randomly initialised ResNet-18 with random BN statistics, saved in torchvision naming."""
    torch.manual_seed(seed)
    net = ResNet18()
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0.0, 0.1)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0.0, 0.1)
    state = net.state_dict()
    torch.save(state, path)
    return state


def test_resnet18_torchvision_checkpoint(tmp_path: Path) -> None:
    state = _resnet_checkpoint(tmp_path / "resnet18.pth")
    names = set(state)
    assert len(names) == 122  # torchvision resnet18().state_dict() has 122 entries
    for k in ("conv1.weight", "bn1.running_var", "layer1.0.conv1.weight", "layer1.1.bn2.bias",
              "layer2.0.downsample.0.weight", "layer3.0.downsample.1.running_mean",
              "layer4.1.bn2.num_batches_tracked", "fc.weight", "fc.bias"):
        assert k in names, k
    fx = FeatureExtractor("resnet18", checkpoint=tmp_path / "resnet18.pth")
    images = _random_images(2, 240, 320, seed=1)
    plain = ResNet18()
    plain.load_state_dict(state)
    with torch.inference_mode():
        full, logits = plain.eval().forward_all(_normalise_input(images, IMAGENET_MEAN, IMAGENET_STD))
    assert logits.shape == (2, 1000)
    for level, (stride, channels) in {"fine": (4, 64), "mid": (8, 128), "coarse": (16, 256)}.items():
        assert fx.stride(level) == stride and fx.channels(level) == channels
        f = fx.extract(images, level)
        assert tuple(f.shape) == (2, channels, 240 // stride, 320 // stride)
        torch.testing.assert_close(f, F.normalize(full[level], dim=1), atol=2e-4, rtol=0)


def test_resnet18_bad_checkpoints_are_rejected(tmp_path: Path) -> None:
    state = _resnet_checkpoint(tmp_path / "good.pth")
    truncated = {k: v for k, v in state.items() if not k.startswith("layer4")}
    torch.save(truncated, tmp_path / "truncated.pth")
    with pytest.raises(FeatureError, match=r"missing keys: layer4\.0\.") as e:
        FeatureExtractor("resnet18", checkpoint=tmp_path / "truncated.pth")
    assert "truncated.pth" in str(e.value)

    extra = dict(state, **{"head.weight": torch.zeros(3)})
    torch.save(extra, tmp_path / "extra.pth")
    with pytest.raises(FeatureError, match=r"unexpected keys: head\.weight"):
        FeatureExtractor("resnet18", checkpoint=tmp_path / "extra.pth")

    wrong = dict(state, **{"layer2.0.conv1.weight": torch.zeros(128, 64, 5, 5)})
    torch.save(wrong, tmp_path / "wrong.pth")
    with pytest.raises(FeatureError, match=r"wrong shapes: layer2\.0\.conv1\.weight"):
        FeatureExtractor("resnet18", checkpoint=tmp_path / "wrong.pth")

    cut = (tmp_path / "good.pth").read_bytes()
    (tmp_path / "cut.pth").write_bytes(cut[: len(cut) // 2])
    with pytest.raises(FeatureError, match=r"cannot read checkpoint .*cut\.pth"):
        FeatureExtractor("resnet18", checkpoint=tmp_path / "cut.pth")

    # a ResNet checkpoint does not fit EfficientNet-Lite0 either
    with pytest.raises(FeatureError, match=r"does not fit EfficientNetLite0"):
        FeatureExtractor("efficientnet-lite0", checkpoint=tmp_path / "good.pth")


def test_lite0_checkpoint_override(tmp_path: Path) -> None:
    ckpt = load_checkpoint(efficientnet_lite0_checkpoint_path())
    ckpt["_fc.bias"] = ckpt["_fc.bias"] + 1.0      # a different but complete checkpoint
    torch.save({"state_dict": ckpt}, tmp_path / "lite0.pth")
    fx = FeatureExtractor(checkpoint=str(tmp_path / "lite0.pth"))
    images = _random_images(1, 64, 96)
    torch.testing.assert_close(fx.extract(images, "coarse"), FeatureExtractor().extract(images, "coarse"))
    torch.testing.assert_close(fx.network._fc.bias, ckpt["_fc.bias"])


# --------------------------------------------------------------------------- registry, errors

class _TinyBackbone(torch.nn.Module):
    strides = {"fine": 2, "mid": 4, "coarse": 8}
    channels = {"fine": 4, "mid": 4, "coarse": 4}
    input_mean = (0.0, 0.0, 0.0)
    input_std = (255.0, 255.0, 255.0)

    def __init__(self) -> None:
        super().__init__()
        self.convs = torch.nn.ModuleList(
            [torch.nn.Conv2d(3 if i == 0 else 4, 4, 3, 2, 1) for i in range(3)])

    def forward_level(self, x: torch.Tensor, level: str) -> torch.Tensor:
        for conv in self.convs[: {"fine": 1, "mid": 2, "coarse": 3}[level]]:
            x = torch.relu(conv(x)) + 0.01
        return x


def test_register_backbone(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(feat_mod, "_REGISTRY", dict(feat_mod._REGISTRY))
    seen = {}

    def builder(checkpoint, device):
        seen["args"] = (checkpoint, device)
        return _TinyBackbone()

    register_backbone("tiny", builder)
    assert available_backbones() == ["efficientnet-lite0", "resnet18", "tiny"]
    fx = FeatureExtractor("tiny", checkpoint="unused.pth", max_batch=2)
    assert seen["args"] == ("unused.pth", torch.device("cpu"))
    f = fx.extract(_random_images(5, 32, 48), "coarse")
    assert f.shape == (5, 4, 4, 6) and fx.stride("coarse") == 8
    torch.testing.assert_close(torch.linalg.vector_norm(f, dim=1), torch.ones(5, 4, 6))

    register_backbone("broken", lambda checkpoint, device: torch.nn.Linear(2, 2))
    with pytest.raises(FeatureError, match="'broken' returned Linear"):
        FeatureExtractor("broken")
    with pytest.raises(FeatureError, match="not callable"):
        register_backbone("x", 3)


def test_feature_errors(fx: FeatureExtractor, tmp_path: Path) -> None:
    with pytest.raises(FeatureError, match=r"unknown backbone 'vgg99'; available: efficientnet-lite0, resnet18"):
        FeatureExtractor("vgg99")
    with pytest.raises(FeatureError, match="needs checkpoint=<path"):
        FeatureExtractor("resnet18")
    missing = tmp_path / "nope" / "weights.pth"
    with pytest.raises(FeatureError, match=f"checkpoint not found: '{missing}'"):
        FeatureExtractor("resnet18", checkpoint=missing)
    torch.save([1, 2, 3], tmp_path / "list.pth")
    with pytest.raises(FeatureError, match="not a state dict"):
        FeatureExtractor(checkpoint=tmp_path / "list.pth")
    with pytest.raises(FeatureError, match="unknown feature level 'conv3'"):
        fx.extract(_random_images(1, 32, 32), "conv3")
    with pytest.raises(FeatureError, match="'layer9'"):
        fx.stride("layer9")
    with pytest.raises(FeatureError, match="invalid device 'gpu0'"):
        FeatureExtractor(device="gpu0")
    with pytest.raises(FeatureError, match="max_batch"):
        FeatureExtractor(max_batch=0)
    with pytest.raises(FeatureError, match="max_batch_pixels must be None or an int >= 0, got -1"):
        FeatureExtractor(max_batch_pixels=-1)
    with pytest.raises(FeatureError, match="uint8, got numpy float32"):
        fx.extract(np.zeros((1, 32, 32, 3), np.float32), "fine")
    with pytest.raises(FeatureError, match=r"got \(1, 32, 32, 4\)"):
        fx.extract(np.zeros((1, 32, 32, 4), np.uint8), "fine")
    with pytest.raises(FeatureError, match=r"got \(0, 32, 32, 3\)"):
        fx.extract(np.zeros((0, 32, 32, 3), np.uint8), "fine")
    with pytest.raises(FeatureError, match="smaller than the 'coarse' stride 16"):
        fx.extract(np.zeros((1, 8, 32, 3), np.uint8), "coarse")
    with pytest.raises(FeatureError, match="numpy array or torch tensor, got list"):
        fx.extract([[0]], "fine")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_unavailable_is_a_clear_error() -> None:
    with pytest.raises(FeatureError, match="'cuda' requested but CUDA is not available"):
        FeatureExtractor(device="cuda")
    with pytest.raises(FeatureError, match="'cuda:1' requested but CUDA is not available"):
        FeatureExtractor(device="cuda:1")


def test_half_on_cpu_is_close_to_float(fx: FeatureExtractor) -> None:
    images = _random_images(2, 120, 160, seed=7)
    fx16 = FeatureExtractor(half=True)
    assert fx16.dtype == torch.float16
    for level in LEVELS:
        f16 = fx16.extract(images, level)
        assert f16.dtype == torch.float16
        cos = (f16.float() * fx.extract(images, level)).sum(1)
        assert float(cos.min()) > 0.99, level


# --------------------------------------------------------------------------- CUDA

@needs_cuda
def test_cuda_fp16_close_to_cpu_fp32(fx: FeatureExtractor) -> None:
    images = _random_images(5, 240, 320, seed=11)
    gpu = FeatureExtractor(device="cuda", max_batch=2)
    assert gpu.dtype == torch.float16 and gpu.device.type == "cuda"
    gpu32 = FeatureExtractor(device="cuda", half=False)
    for level in LEVELS:
        f16 = gpu.extract(images, level)
        assert f16.device.type == "cuda" and f16.dtype == torch.float16
        ref = fx.extract(images, level)
        assert float((f16.float().cpu() * ref).sum(1).min()) > 0.99, level
        torch.testing.assert_close(gpu32.extract(torch.from_numpy(images).cuda(), level).cpu(), ref,
                                   atol=2e-3, rtol=0)
