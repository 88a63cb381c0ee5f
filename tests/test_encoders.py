"""One suite over every registered tensor encoder (a new registration is tested at once), plus per-modality checks.

Every encoder must offer `example_input_shape()` (classmethod) and `fake_input(batch, seed)`, openpi style.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import encoders  # noqa: F401  (registers the built-in encoders)
from encoders.audio import log_mel, mel_spectrogram
from encoders.pointcloud import PointCloudEncoder
from encoders.text import MINILM_DIM, TextEncoder
from ppsmm.registry import ENCODERS
from ppsmm.specs import SpecError

torch.set_num_threads(1)

NON_TENSOR_ENCODERS = {"text"}  # takes a list of strings; tested separately below
# (encoder name, input shape or None for its example shape, constructor options): every registered tensor encoder
# on defaults, plus the options and sizes the built-ins promise (tokens, XYZ+RGB clouds, 64-128 px, mono audio).
CASES = [(name, None, {}) for name in ENCODERS.names() if name not in NON_TENSOR_ENCODERS] + [
    ("rgb", (128, 128, 3), {}),
    ("rgb", (96, 80, 3), {"tokens": True}),
    ("pointcloud", (256, 6), {}),
    ("audio", (1, 1600), {"n_mels": 32}),
    ("audio", (2, 3200), {"ild": False, "f_min": 50.0, "f_max": 7000.0}),
]
CASE_IDS = [f"{n}-{'x'.join(map(str, s)) if s else 'default'}{'-' + '-'.join(k) if k else ''}" for n, s, k in CASES]
WRONG_DTYPES = (torch.float32, torch.float64, torch.uint8, torch.int64)


def build(name: str, shape: tuple[int, ...] | None, kwargs: dict, seed: int = 0, out_dim: int = 32) -> torch.nn.Module:
    cls = ENCODERS.get(name)
    assert hasattr(cls, "example_input_shape") and hasattr(cls, "fake_input"), (
        f"encoder {name!r} must define example_input_shape() and fake_input(batch, seed) to be tested")
    torch.manual_seed(seed)
    return cls(shape or cls.example_input_shape(), out_dim=out_dim, **kwargs).eval()


@pytest.mark.parametrize("name,shape,kwargs", CASES, ids=CASE_IDS)
def test_output_matches_declared_shape_and_is_finite(name, shape, kwargs):
    enc = build(name, shape, kwargs)
    out = enc(enc.fake_input(3))
    assert tuple(out.shape) == (3, *enc.output_shape(enc.input_shape))
    assert out.shape[-1] == 32
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("name,shape,kwargs", CASES, ids=CASE_IDS)
def test_gradients_reach_every_parameter(name, shape, kwargs):
    enc = build(name, shape, kwargs).train()
    out = enc(enc.fake_input(4))
    # A random projection, not out.sum(): the sum of a LayerNorm output has zero gradient.
    weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))
    (out * weights).sum().backward()
    params = dict(enc.named_parameters())
    assert params, f"{name} has no parameters"
    for pname, p in params.items():
        assert p.grad is not None, f"{name}.{pname} got no gradient"
        assert p.grad.abs().sum() > 0, f"{name}.{pname} gradient is zero everywhere"


@pytest.mark.parametrize("name,shape,kwargs", CASES, ids=CASE_IDS)
def test_same_seed_gives_same_output(name, shape, kwargs):
    enc_a, enc_b, enc_c = build(name, shape, kwargs, seed=7), build(name, shape, kwargs, seed=7), \
        build(name, shape, kwargs, seed=8)
    x = enc_a.fake_input(2)
    assert torch.equal(enc_a(x), enc_b(x))
    assert not torch.equal(enc_a(x), enc_c(x)), "different seeds should give different initialisations"


@pytest.mark.parametrize("name,shape,kwargs", CASES, ids=CASE_IDS)
def test_sample_does_not_depend_on_rest_of_batch(name, shape, kwargs):
    # Training mode, where BatchNorm-style batch statistics would couple the samples.
    enc = build(name, shape, kwargs).train()
    x = enc.fake_input(4, seed=0)
    other = x.clone()
    other[1:] = enc.fake_input(3, seed=1)
    with torch.no_grad():
        torch.manual_seed(0)
        out_x = enc(x)
        torch.manual_seed(0)
        out_other = enc(other)
    assert not torch.allclose(out_x[1:], out_other[1:])  # the rest of the batch really changed
    torch.testing.assert_close(out_x[0], out_other[0], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name,shape,kwargs", CASES, ids=CASE_IDS)
def test_wrong_shape_raises_spec_error(name, shape, kwargs):
    enc = build(name, shape, kwargs)
    x = enc.fake_input(2)
    with pytest.raises(SpecError, match=r"expects shape"):
        enc(torch.cat([x, x[..., :1]], dim=-1))  # one element too many on the last axis
    with pytest.raises(SpecError, match=r"expects shape"):
        enc(x[0])  # batch axis missing


@pytest.mark.parametrize("name,shape,kwargs", CASES, ids=CASE_IDS)
def test_wrong_dtype_raises_spec_error(name, shape, kwargs):
    enc = build(name, shape, kwargs)
    assert enc.input_dtypes, f"{name} must declare input_dtypes"
    wrong = next(d for d in WRONG_DTYPES if d not in enc.input_dtypes)
    with pytest.raises(SpecError, match=rf"expects dtype.*got {wrong}"):
        enc(enc.fake_input(2).to(wrong))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("name,shape,kwargs", CASES, ids=CASE_IDS)
def test_runs_on_cuda_like_on_cpu(name, shape, kwargs):
    """Everything, the mel spectrogram included, runs on the input's device (not verified on this CPU-only VM)."""
    enc = build(name, shape, kwargs)
    x = enc.fake_input(2)
    with torch.no_grad():
        expected = enc(x)
        actual = enc.to("cuda")(x.to("cuda"))
    assert actual.device.type == "cuda"
    torch.testing.assert_close(actual.cpu(), expected, rtol=1e-2, atol=1e-2)  # TF32 convs on GPU


@pytest.mark.parametrize("name,shape", [("rgb", (64, 64, 4)), ("pointcloud", (512, 4)), ("audio", (2, 100)),
                                        ("state", (3, 2)), ("audio", (1, 3200))])
def test_bad_construction_shape_raises(name, shape):
    kwargs = {"ild": True} if shape == (1, 3200) else {}
    cls = ENCODERS.get(name)
    with pytest.raises(SpecError, match=cls.__name__):
        cls(shape, **kwargs)


def test_pointcloud_is_invariant_to_point_order():
    torch.manual_seed(0)
    enc = PointCloudEncoder((512, 6), out_dim=64).eval()
    x = enc.fake_input(3)
    perm = torch.randperm(512)
    with torch.no_grad():
        torch.testing.assert_close(enc(x), enc(x[:, perm]), rtol=0, atol=1e-6)
        assert not torch.allclose(enc(x), enc(x + 0.05))  # while still sensitive to where the points are


def test_pointcloud_pools_before_its_last_relu_exactly(monkeypatch):
    # The encoder applies its last ReLU after the max over points; the textbook order (ReLU per point, then max),
    # written out here and behind the benchmark's flag, must give the same features and parameter gradients.
    from encoders import pointcloud

    torch.manual_seed(0)
    enc = PointCloudEncoder((256, 3), out_dim=32)
    x = enc.fake_input(4)

    def textbook(points: torch.Tensor) -> torch.Tensor:
        h = points
        for layer in enc.point_mlp:
            h = torch.relu(h) if isinstance(layer, torch.nn.ReLU) else layer(h)
        return enc.proj(h.max(dim=1).values)

    def flagged_off(points: torch.Tensor) -> torch.Tensor:
        monkeypatch.setattr(pointcloud.PointCloudEncoder, "pool_before_last_relu", False)
        try:
            return enc(points)
        finally:
            monkeypatch.setattr(pointcloud.PointCloudEncoder, "pool_before_last_relu", True)

    grads = []
    for forward in (enc, textbook, flagged_off):
        enc.zero_grad()
        out = forward(x)
        (out * torch.linspace(-1, 1, out.shape[-1])).sum().backward()
        grads.append((out.detach(), [p.grad.clone() for p in enc.parameters()]))
    for other in grads[1:]:
        torch.testing.assert_close(grads[0][0], other[0], rtol=0, atol=0)
        for fast, slow in zip(grads[0][1], other[1]):
            torch.testing.assert_close(fast, slow, rtol=0, atol=0)


MEL_SETTINGS = {"full": (0.0, None), "band": (20.0, 6000.0)}
LIBROSA_MELS = Path(__file__).parent / "fixtures" / "librosa_mels.safetensors"
"""librosa 0.11's power mel spectrograms of `mel_signals()` for each of MEL_SETTINGS, written by
`librosa_mels()` (`python -c "from tests.test_encoders import write_librosa_mels; write_librosa_mels()"`): the
fast tier compares against them without importing librosa (its import and numba compilation took 21 s of the
default tier); `test_the_librosa_fixture_is_what_librosa_computes` (slow) recomputes them."""


def mel_signals() -> dict[str, np.ndarray]:
    """A tone in faint noise and loud noise, 0.2 s at 16 kHz, float32."""
    rng = np.random.default_rng(0)
    t = np.arange(3200) / 16000
    tone = 0.1 * np.sin(2 * np.pi * 1234 * t) + 1e-3 * rng.standard_normal(3200)
    noise = 0.3 * rng.standard_normal(3200)
    return {"tone": tone.astype(np.float32), "noise": noise.astype(np.float32)}


def librosa_mels() -> dict[str, np.ndarray]:
    """librosa's power mel spectrograms (Hann, centred reflect padding, Slaney mel scale and norm), (64, 21) each."""
    import librosa

    return {f"{signal}/{setting}": librosa.feature.melspectrogram(
                y=y, sr=16000, n_fft=400, hop_length=160, win_length=400, window="hann", center=True,
                pad_mode="reflect", power=2.0, n_mels=64, fmin=f_min, fmax=f_max, htk=False, norm="slaney")
            for signal, y in mel_signals().items() for setting, (f_min, f_max) in MEL_SETTINGS.items()}


def write_librosa_mels() -> None:
    from safetensors.numpy import save_file

    save_file({k: np.ascontiguousarray(v, dtype=np.float32) for k, v in librosa_mels().items()}, str(LIBROSA_MELS))


@pytest.mark.parametrize("setting", sorted(MEL_SETTINGS))
def test_mel_spectrogram_matches_librosa(setting):
    """Power mel spectrograms agree with librosa 0.11 configured identically (the committed fixture). Measured in
    float32: max relative error per bin 5.8e-5 (bins above 1e-6 of the peak), max error relative to the peak
    2.2e-6, max log difference 4e-4 dB; tolerance 1e-3 relative."""
    from safetensors.numpy import load_file

    refs = load_file(str(LIBROSA_MELS))
    f_min, f_max = MEL_SETTINGS[setting]
    for signal, y in mel_signals().items():
        ref = refs[f"{signal}/{setting}"]
        ours = mel_spectrogram(torch.from_numpy(y), f_min=f_min, f_max=f_max).numpy()
        assert ours.shape == ref.shape == (64, 21)
        significant = ref > 1e-6 * ref.max()
        rel = np.abs(ours - ref)[significant] / ref[significant]
        assert rel.max() < 1e-3, f"{signal}/{setting}: max relative error {rel.max():.2e}"


@pytest.mark.slow
def test_the_librosa_fixture_is_what_librosa_computes():
    from safetensors.numpy import load_file

    refs, live = load_file(str(LIBROSA_MELS)), librosa_mels()
    assert refs.keys() == live.keys()
    for name, ref in refs.items():
        np.testing.assert_allclose(ref, live[name], rtol=1e-6, atol=0, err_msg=name)


def test_log_mel_is_batched_fixed_and_level_sensitive():
    wave = torch.from_numpy(np.random.default_rng(1).standard_normal((3, 2, 3200)).astype(np.float32)) * 0.1
    out = log_mel(wave)
    assert out.shape == (3, 2, 64, 21) and torch.isfinite(out).all()
    torch.testing.assert_close(log_mel(wave[1:2]), out[1:2])  # no data-dependent normalisation across a batch
    # 20 dB louder = +20 dB in every bin, i.e. +20 / DB_SCALE in normalised units.
    from encoders.audio import DB_SCALE
    torch.testing.assert_close(log_mel(10 * wave) - out, torch.full_like(out, 20.0 / DB_SCALE), atol=1e-3, rtol=0)


def test_text_encoder_checks_input_and_has_no_frozen_params():
    assert list(TextEncoder().parameters()) == []  # the MiniLM is not a submodule: nothing trainable
    assert sum(p.numel() for p in TextEncoder(out_dim=16).parameters()) == MINILM_DIM * 16 + 16
    assert TextEncoder().output_shape() == (MINILM_DIM,)
    with pytest.raises(SpecError, match="list of B strings"):
        TextEncoder()("pick up the phone")
    with pytest.raises(SpecError, match="every item to be str"):
        TextEncoder()(["ok", 3])
    with pytest.raises(SpecError, match="input_shape"):
        TextEncoder((2,))


TEXT_SCRIPT = """
import json, torch
from encoders.text import TextEncoder, load_minilm
enc = TextEncoder()
assert load_minilm.cache_info().currsize == 0, "loaded before first use"
texts = ["pick up the ringing phone", "put the red marble in the cup", "pick up the ringing phone"]
a = enc(texts)
b = enc(list(reversed(texts)))
proj = TextEncoder(out_dim=16)
print(json.dumps({"shape": list(a.shape), "norms": a.norm(dim=1).tolist(), "cache": enc.cache_size,
                  "same": bool(torch.equal(a, b.flip(0))), "dup": bool(torch.equal(a[0], a[2])),
                  "cos": float(a[0] @ a[1]), "proj": list(proj(texts[:2]).shape)}))
"""


@pytest.mark.slow
def test_text_encoder_offline_deterministic_cached(tmp_path: Path):
    """Runs in a fresh process with HF_HUB_OFFLINE=1 and an empty HF cache: the model must come from the package."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "HF_HOME": str(tmp_path),
           "OPENBLAS_NUM_THREADS": "1"}
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", TEXT_SCRIPT], env=env, cwd=root, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["shape"] == [3, MINILM_DIM] and result["proj"] == [2, 16]
    assert np.allclose(result["norms"], 1.0, atol=1e-4)  # all-MiniLM-L6-v2 ends in a Normalize module
    assert result["cache"] == 2 and result["same"] and result["dup"]
    assert 0.0 < result["cos"] < 0.95  # different instructions, different embeddings


def _two_clusters(offset: float = 0.0) -> torch.Tensor:
    """`(1, 40, 3)`: 20 points within 1 cm of (-0.2, 0, 0.02) and 20 within 1 cm of (0.2 + offset, 0, 0.02)."""
    jitter = 0.01 * (torch.rand((2, 20, 3), generator=torch.Generator().manual_seed(0)) - 0.5)
    centres = torch.tensor([[-0.2, 0.0, 0.02], [0.2 + offset, 0.0, 0.02]])
    return (centres[:, None] + jitter).reshape(1, 40, 3)


def test_grouped_pointcloud_puts_each_object_in_its_own_group():
    from encoders.pointcloud_groups import GroupedPointCloudEncoder

    enc = GroupedPointCloudEncoder((40, 3), out_dim=16, groups=2, group_size=20)
    centroids, members = enc.group(_two_clusters())
    sides = torch.sign(members[0, :, :, 0])  # (2 groups, 20 points): the x side each member lies on
    assert {int(sides[0, 0]), int(sides[1, 0])} == {-1, 1}
    assert bool((sides == sides[:, :1]).all()), "a group mixed points of the two clusters"


def test_grouped_pointcloud_token_moves_with_its_object_only():
    # Moving one object 5 cm changes the token of its group and leaves the other object's token as it was: where
    # each object is survives the pooling (what the global PointNet loses, results/marble-probe).
    from encoders.pointcloud_groups import GroupedPointCloudEncoder

    torch.manual_seed(0)
    enc = GroupedPointCloudEncoder((40, 3), out_dim=16, groups=2, group_size=20).eval()
    with torch.no_grad():
        before, after = enc(_two_clusters()), enc(_two_clusters(offset=0.05))
    left = [int(i) for i in torch.argsort(enc.group(_two_clusters())[0][0, :, 0])]  # group order by x
    moved = [int(i) for i in torch.argsort(enc.group(_two_clusters(0.05))[0][0, :, 0])]
    torch.testing.assert_close(before[0, left[0]], after[0, moved[0]], rtol=0, atol=1e-6)
    assert (before[0, left[1]] - after[0, moved[1]]).abs().max() > 1e-3


def test_grouped_pointcloud_is_invariant_to_point_order():
    from encoders.pointcloud_groups import GroupedPointCloudEncoder

    torch.manual_seed(0)
    enc = GroupedPointCloudEncoder((512, 3), out_dim=32).eval()
    x = enc.fake_input(3)
    with torch.no_grad():
        torch.testing.assert_close(enc(x), enc(x[:, torch.randperm(512)]), rtol=0, atol=1e-6)


@pytest.mark.parametrize("option,value", [("groups", 0), ("groups", 600), ("group_size", 1.5), ("scale", -1.0),
                                          ("groups", True)])
def test_grouped_pointcloud_refuses_bad_options_by_name(option, value):
    from encoders.pointcloud_groups import GroupedPointCloudEncoder

    with pytest.raises(SpecError, match=f"{option} must be .*got {value!r}"):
        GroupedPointCloudEncoder((512, 3), **{option: value})
