"""Audio encoder: log-mel spectrograms (torchaudio, on the input's device) of each microphone + a small conv net."""
from __future__ import annotations

import functools
from typing import ClassVar

import torch
import torchaudio
from torch import nn

from encoders._common import require, seeded_generator
from ppsmm.encoder import SensorEncoder
from ppsmm.registry import ENCODERS

# Fixed, data-independent normalisation of the log-mel power in dB: `(dB - DB_OFFSET) / DB_SCALE`, clamped below at
# AMIN (= -100 dB). Measured with the default parameters on 0.2 s windows: white noise of std 1e-3 sits at -71..-46 dB
# (median -55), a two-tone ringtone of amplitude 0.1 over it peaks at +2 dB, the same at amplitude 1 at +22 dB;
# so noise maps to about -0.6, the ringtone peak to 1.7 (2.5 at full scale) and digital silence to -2.4.
AMIN = 1e-10
DB_OFFSET = -40.0
DB_SCALE = 25.0
# Level differences between mics: directional mics differ by up to about +-16 dB (docs/design.md section 2), so
# dividing by 10 dB keeps the ILD channel of order one.
ILD_SCALE_DB = 10.0


@functools.lru_cache(maxsize=16)
def _mel_transform(sample_rate: int, n_fft: int, hop_length: int, n_mels: int, f_min: float,
                   f_max: float | None) -> torchaudio.transforms.MelSpectrogram:
    return make_mel_transform(sample_rate, n_fft, hop_length, n_mels, f_min, f_max)


def make_mel_transform(sample_rate: int = 16000, n_fft: int = 400, hop_length: int = 160, n_mels: int = 64,
                       f_min: float = 0.0, f_max: float | None = None) -> torchaudio.transforms.MelSpectrogram:
    """The power mel spectrogram used everywhere in ppsmm, configured to equal librosa's defaults.

    Matches `librosa.feature.melspectrogram(y, sr, n_fft, hop_length, win_length=n_fft, window="hann",
    center=True, pad_mode="reflect", power=2.0, n_mels, fmin, fmax, htk=False, norm="slaney")`:
    periodic Hann window, centred frames with reflect padding, Slaney mel scale and Slaney area normalisation.
    """
    return torchaudio.transforms.MelSpectrogram(
        sample_rate=sample_rate, n_fft=n_fft, win_length=n_fft, hop_length=hop_length, f_min=f_min, f_max=f_max,
        n_mels=n_mels, window_fn=torch.hann_window, power=2.0, center=True, pad_mode="reflect",
        norm="slaney", mel_scale="slaney")


def mel_spectrogram(waveform: torch.Tensor, sample_rate: int = 16000, n_fft: int = 400, hop_length: int = 160,
                    n_mels: int = 64, f_min: float = 0.0, f_max: float | None = None) -> torch.Tensor:
    """Power mel spectrogram `(..., T)` -> `(..., n_mels, 1 + T // hop_length)`, computed on `waveform.device`."""
    transform = _mel_transform(sample_rate, n_fft, hop_length, n_mels, float(f_min), f_max)
    return transform.to(device=waveform.device, dtype=waveform.dtype)(waveform)


def power_to_normalized_db(mel: torch.Tensor) -> torch.Tensor:
    """Log compression + the fixed normalisation: `(10 log10(max(mel, AMIN)) - DB_OFFSET) / DB_SCALE`."""
    return (10.0 * torch.log10(mel.clamp_min(AMIN)) - DB_OFFSET) / DB_SCALE


def log_mel(waveform: torch.Tensor, sample_rate: int = 16000, n_fft: int = 400, hop_length: int = 160,
            n_mels: int = 64, f_min: float = 0.0, f_max: float | None = None) -> torch.Tensor:
    """Normalised log-mel `(..., T)` -> `(..., n_mels, frames)`; see `mel_spectrogram` and `power_to_normalized_db`."""
    return power_to_normalized_db(mel_spectrogram(waveform, sample_rate, n_fft, hop_length, n_mels, f_min, f_max))


def _conv_block(c_in: int, c_out: int, stride: int) -> list[nn.Module]:
    # GroupNorm keeps samples independent of their batch.
    return [nn.Conv2d(c_in, c_out, 3, stride, 1), nn.GroupNorm(8, c_out), nn.ReLU()]


def _conv_trunk(in_channels: int) -> list[nn.Module]:
    """Layers `(B, C, mel, frames)` -> `(B, 128, mel / 4, frames / 4)` (a flat list, so the pooled net keeps the
    parameter names of earlier checkpoints)."""
    return [*_conv_block(in_channels, 32, 1), *_conv_block(32, 64, 2), *_conv_block(64, 128, 2)]


def _conv_net(in_channels: int, out_dim: int) -> nn.Sequential:
    # Pooling to a 4 x 2 (mel x time) grid keeps coarse frequency structure (which tone) while forgetting exact
    # timing within the window.
    return nn.Sequential(*_conv_trunk(in_channels), nn.AdaptiveAvgPool2d((4, 2)), nn.Flatten(),
                         nn.Linear(128 * 4 * 2, out_dim))


@ENCODERS.register("audio")
class AudioEncoder(SensorEncoder):
    """Raw microphone waveforms `(B, M, T)` float32 -> log-mel images -> conv net -> `(B, out_dim)`.

    Args:
        input_shape: `(M, T)`: M microphones, T samples (default 2 x 3200 = 0.2 s at 16 kHz).
        out_dim: feature width.
        sample_rate, n_fft, hop_length, n_mels, f_min, f_max: the mel spectrogram (defaults: 25 ms windows, 10 ms
            hop, 64 mel bands up to Nyquist).
        ild: add M - 1 inter-microphone level-difference channels (log-mel of mic m minus mic 0); None -> on when
            M >= 2. The level difference tells the direction of a sound (docs/design.md section 2, Phone).
        tokens: False -> one pooled `(B, out_dim)` feature; True -> a `token_grid[0] x token_grid[1]`
            (mel x time) grid of tokens `(B, T, out_dim)` with learned position embeddings, as the authors' audio
            CNN keeps a grid over frequency and time for the transformer to attend to.
        token_grid: (mel cells, time cells) of the token grid.
    """

    input_dtypes: ClassVar[tuple[torch.dtype, ...]] = (torch.float32,)

    def __init__(self, input_shape: tuple[int, ...], out_dim: int = 128, sample_rate: int = 16000,
                 n_fft: int = 400, hop_length: int = 160, n_mels: int = 64, f_min: float = 0.0,
                 f_max: float | None = None, ild: bool | None = None, tokens: bool = False,
                 token_grid: tuple[int, int] = (8, 4)):
        super().__init__(input_shape, out_dim)
        name = type(self).__name__
        require(len(self.input_shape) == 2, name, "input_shape", "(M, T)", self.input_shape)
        mics, samples = self.input_shape
        # Reflect padding of the centred STFT needs more samples than half a window.
        require(samples > n_fft // 2, name, "window length T", f"> n_fft // 2 = {n_fft // 2}", samples)
        self.ild = mics >= 2 if ild is None else bool(ild)
        require(not self.ild or mics >= 2, name, "microphones M with ild=True", ">= 2", mics)
        self.sample_rate, self.hop_length, self.n_mels = int(sample_rate), int(hop_length), int(n_mels)
        self.mel = make_mel_transform(sample_rate, n_fft, hop_length, n_mels, f_min, f_max)
        channels = mics + (mics - 1 if self.ild else 0)
        self.tokens, self.token_grid = bool(tokens), (int(token_grid[0]), int(token_grid[1]))
        if self.tokens:
            cells = self.token_grid[0] * self.token_grid[1]
            self.net = nn.Sequential(*_conv_trunk(channels), nn.AdaptiveAvgPool2d(self.token_grid))
            self.proj = nn.Linear(128, self.out_dim)
            self.pos_embedding = nn.Parameter(0.02 * torch.randn(cells, self.out_dim))
        else:
            self.net = _conv_net(channels, self.out_dim)

    def output_shape(self, input_shape: tuple[int, ...] | None = None) -> tuple[int, ...]:
        if self.tokens:
            return (self.token_grid[0] * self.token_grid[1], self.out_dim)
        return (self.out_dim,)

    def frames(self) -> int:
        """Number of spectrogram frames for this encoder's window: `1 + T // hop_length` (centred STFT)."""
        return 1 + self.input_shape[1] // self.hop_length

    def spectrogram_channels(self, x: torch.Tensor) -> torch.Tensor:
        """`(B, M, T)` -> normalised log-mel channels `(B, M [+ M - 1], n_mels, frames)`."""
        # Spectrograms in float32 even under bf16 autocast: the mel matmul would otherwise run in bf16 and the
        # log of small powers loses most of its precision.
        with torch.autocast(device_type=x.device.type, enabled=False):
            db = 10.0 * torch.log10(self.mel(x.float()).clamp_min(AMIN))  # (B, M, n_mels, frames)
        channels = [(db - DB_OFFSET) / DB_SCALE]
        if self.ild:
            channels.append((db[:, 1:] - db[:, :1]) / ILD_SCALE_DB)
        return torch.cat(channels, dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """`(B, M, T)` float32 -> `(B, out_dim)`, or tokens `(B, mel cells * time cells, out_dim)`."""
        self.check_input(x, "audio")
        features = self.net(self.spectrogram_channels(x))
        if not self.tokens:
            return features
        grid = features.flatten(2).transpose(1, 2)  # (B, cells, 128), mel-major
        return self.proj(grid) + self.pos_embedding

    @classmethod
    def example_input_shape(cls) -> tuple[int, ...]:
        """Two microphones, 0.2 s at 16 kHz (docs/design.md observation conventions)."""
        return (2, 3200)

    def fake_input(self, batch: int, seed: int = 0) -> torch.Tensor:
        """A random-pitch tone at a random level per mic plus weak noise `(B, M, T)` float32."""
        gen = seeded_generator(seed)
        mics, samples = self.input_shape
        t = torch.arange(samples) / self.sample_rate
        freq = 400.0 + 2000.0 * torch.rand((batch, 1, 1), generator=gen)
        level = 0.2 * torch.rand((batch, mics, 1), generator=gen)
        noise = 1e-3 * torch.randn((batch, mics, samples), generator=gen)
        return level * torch.sin(2 * torch.pi * freq * t) + noise
