"""The frame-only baseline: a small CNN on the last frame of each window (the paper's YOLO-AEB).

The paper compares its MLLM with YOLO-AEB, a detector that sees one image: "Since the YOLO model
processes single images, we take the last frame from each video split as input". We have no
YOLO weights, so the stand-in is a classifier trained from scratch on the same train split: it
reads only the last frame and predicts the three meta-actions; its brake probability is the
softmax probability of `emergency_braking`. Vision without language, without the AEB-Prompt
and without motion (one frame cannot show closing speed): the baseline says how much of the
decision the last frame alone carries.

    frame_baseline_predictions(train_json, test_json) -> [{"id", "answers": {"decision"},
                                                           "brake_probability"}, ...]
        load_last_frames -> train_classifier (FrameClassifier) -> predict

Input: the road crop. The simulator's frames are 384 px with the horizon at mid-height, and the
cues are small (a lit brake light 30 m ahead is a disc ~3 px across). The top third (sky) and
the outer sixths (verges, at +-25 deg and beyond) rarely hold the threat, so the crop keeps
the centre-bottom 2/3 x 2/3 (256 x 256 px at 384) and box-filters it to 128 px: a 2x reduction
that keeps a distant brake light as a red-tinted pixel, where the whole frame at 128 px (3x)
would average it into the car's body (a lit lamp 33 m ahead: red minus green 215 in the crop,
142 in the whole frame). The crop's top edge is 64 px above the horizon at 384 px, so traffic
lamps from ~16 m on and the tops of 4 m trucks from ~10 m on stay in.

Model: four conv3x3 + BN + ReLU blocks (16-32-64-128 channels; a stride-2 stem and max pooling
between blocks, 128 -> 8 px), then global max and mean pooling and one linear layer: ~98k
parameters. Max pooling, not striding alone, so one bright lamp anywhere can fire a feature.
Trained with AdamW, cosine-decayed learning rate, class-balanced cross-entropy (emergencies
are rare) and random horizontal flips (road scenes are near mirror-symmetric for braking).

Cost on the reference machine (2 CPU cores, torch 2.13 CPU, 2 threads), measured: 2.5-3 ms
per training sample per epoch at 128 px with the cores to itself, 4.7-5.5 ms while they are
shared with other work: 25-50 s per epoch on 9,000 samples, so DEFAULT_EPOCHS = 6 trains in
~2.5-5 min; loading 9,000 PNG frames takes ~35 s (3.6 ms each), predicting ~2.6 ms a frame.
Deterministic: a seed fixes initialisation, shuffling and flips, and training runs with
`torch.use_deterministic_algorithms` on a fixed thread count.
"""

from __future__ import annotations

import contextlib
import math
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Final

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the usual torch alias)
from PIL import Image
from torch import nn
from tqdm import tqdm

from proto import Action
from services.mllm_aeb.prompts import ACTION_WORDS
from training.data.schema import Sample, load_samples

__all__ = ["BRAKE_CLASS", "CLASSES", "DEFAULT_EPOCHS", "FRAME_SIZE", "ROAD_CROP",
           "FrameClassifier", "frame_baseline_predictions", "load_last_frames", "predict",
           "train_classifier"]

CLASSES: Final = (Action.NORMAL, Action.EARLY_WARNING, Action.EMERGENCY_BRAKING)  # logit order
BRAKE_CLASS: Final = CLASSES.index(Action.EMERGENCY_BRAKING)

FRAME_SIZE: Final = 128  # [px] side of the square network input
ROAD_CROP: Final = (1 / 6, 1 / 3, 5 / 6, 1.0)  # (left, top, right, bottom), fractions of frame
CHANNELS: Final = (16, 32, 64, 128)  # per conv block
INIT_MEAN: Final = (0.5, 0.5, 0.5)  # per-channel pixel mean in [0, 1] until fitted
INIT_STD: Final = (0.25, 0.25, 0.25)
MIN_STD: Final = 1e-3  # floor on a fitted channel std (a flat synthetic channel)

DEFAULT_EPOCHS: Final = 6  # 2.5-5 min on 9,000 samples and 2 CPU cores (module docstring)
BATCH_SIZE: Final = 64
LEARNING_RATE: Final = 3e-3  # AdamW peak, cosine-decayed to 0 over the run
WEIGHT_DECAY: Final = 1e-4
FLIP_PROB: Final = 0.5  # chance of a horizontal flip per training image
PREDICT_BATCH: Final = 256
NUM_THREADS: Final = 2  # the reference machine's cores; fixed so results repeat
STATS_CHUNK: Final = 512  # images per chunk when fitting the normalisation


class FrameClassifier(nn.Module):
    """(N, 3, S, S) uint8 RGB -> (N, 3) logits over CLASSES. Normalises inside (buffers), so
    the model carries what it was trained with."""

    def __init__(self, channels: Sequence[int] = CHANNELS, n_classes: int = len(CLASSES),
                 mean: Sequence[float] = INIT_MEAN, std: Sequence[float] = INIT_STD) -> None:
        super().__init__()
        assert len(channels) >= 1, "need at least one conv block"
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1))
        layers: list[nn.Module] = []
        c_in = 3
        for i, c_out in enumerate(channels):
            stride = 2 if i == 0 else 1  # the stem halves the input: 3x3 still sees every px
            layers += [nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
                       nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]
            if i < len(channels) - 1:
                layers.append(nn.MaxPool2d(2))
            c_in = c_out
        self.features = nn.Sequential(*layers)
        self.head = nn.Linear(2 * c_in, n_classes)  # global max and mean, concatenated

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        assert pixels.dim() == 4 and pixels.shape[1] == 3, f"want (N, 3, S, S), got {pixels.shape}"
        x = (pixels.float() / 255.0 - self.mean) / self.std  # (N, 3, S, S)
        x = self.features(x)  # (N, C, s, s)
        pooled = torch.cat([x.amax(dim=(2, 3)), x.mean(dim=(2, 3))], dim=1)  # (N, 2C)
        return self.head(pooled)  # (N, n_classes)

    def set_normalisation(self, mean: Sequence[float], std: Sequence[float]) -> None:
        self.mean.copy_(torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.std.copy_(torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1))


def load_last_frames(samples: Sequence[Sample], root: str | Path, size: int = FRAME_SIZE, *,
                     crop: tuple[float, float, float, float] = ROAD_CROP,
                     progress: bool = False) -> np.ndarray:
    """(N, 3, size, size) uint8: each sample's last frame (`video[-1]`, relative to `root`,
    the JSON file's folder), cropped to `crop` and box-filtered to `size` px."""
    left, top, right, bottom = crop
    assert 0 <= left < right <= 1 and 0 <= top < bottom <= 1, f"bad crop {crop}"
    out = np.empty((len(samples), 3, size, size), dtype=np.uint8)
    root = Path(root)
    for i, sample in enumerate(tqdm(samples, desc="last frames", unit="frame", file=sys.stderr,
                                    disable=not progress)):
        path = root / sample.video[-1]
        if not path.is_file():
            raise FileNotFoundError(f"sample {sample.id}: frame {path} is missing; frames are "
                                    "read relative to the samples' JSON file")
        with Image.open(path) as img:
            rgb = img.convert("RGB")
            w, h = rgb.size
            box = (left * w, top * h, right * w, bottom * h)
            small = rgb.resize((size, size), Image.Resampling.BOX, box=box)
        out[i] = np.asarray(small).transpose(2, 0, 1)  # (3, size, size)
    return out


def _labels(samples: Sequence[Sample]) -> np.ndarray:
    return np.array([CLASSES.index(s.label) for s in samples], dtype=np.int64)


def _channel_stats(images: np.ndarray) -> tuple[list[float], list[float]]:
    """Per-channel mean and std of (N, 3, S, S) uint8 images, in [0, 1], chunked (no float
    copy of the whole set)."""
    total = np.zeros(3)
    total_sq = np.zeros(3)
    for start in range(0, len(images), STATS_CHUNK):
        chunk = images[start:start + STATS_CHUNK].astype(np.float64) / 255.0
        total += chunk.sum(axis=(0, 2, 3))
        total_sq += (chunk ** 2).sum(axis=(0, 2, 3))
    count = images.shape[0] * images.shape[2] * images.shape[3]
    mean = total / count
    std = np.sqrt(np.maximum(total_sq / count - mean ** 2, 0.0))
    return mean.tolist(), np.maximum(std, MIN_STD).tolist()


def _class_weights(labels: np.ndarray, n_classes: int) -> torch.Tensor:
    """n / (k * count_c) for the k classes present, 0 for absent ones: each class weighs the
    same in the loss however rare it is."""
    counts = np.bincount(labels, minlength=n_classes).astype(np.float64)
    present = counts > 0
    weights = np.zeros(n_classes)
    weights[present] = len(labels) / (present.sum() * counts[present])
    return torch.tensor(weights, dtype=torch.float32)


@contextlib.contextmanager
def _torch_runtime() -> Iterator[None]:
    """Fixed threads and deterministic kernels while inside; the caller's settings after."""
    threads = torch.get_num_threads()
    deterministic = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(NUM_THREADS)
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(deterministic)
        torch.set_num_threads(threads)


def train_classifier(images: np.ndarray, labels: np.ndarray, *, seed: int = 0,
                     epochs: int | None = None, batch_size: int = BATCH_SIZE,
                     lr: float = LEARNING_RATE, progress: bool = True) -> FrameClassifier:
    """A FrameClassifier fitted to (N, 3, S, S) uint8 `images` and (N,) class indices `labels`
    (into CLASSES), in eval mode. Same seed and inputs -> same weights."""
    assert images.ndim == 4 and images.shape[1] == 3 and images.dtype == np.uint8, \
        f"want (N, 3, S, S) uint8 images, got {images.shape} {images.dtype}"
    assert labels.shape == (len(images),), f"want ({len(images)},) labels, got {labels.shape}"
    n = len(images)
    if n < 2:
        raise ValueError(f"need at least 2 training images, got {n}")
    epochs = DEFAULT_EPOCHS if epochs is None else epochs
    if epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs}")
    n_batches = math.ceil(n / batch_size)  # array_split below: every batch has >= 2 (for BN)
    rng = np.random.default_rng(seed)
    with _torch_runtime():
        torch.manual_seed(seed)
        model = FrameClassifier()
        model.set_normalisation(*_channel_stats(images))
        weights = _class_weights(labels, len(CLASSES))
        optimiser = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=WEIGHT_DECAY)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser,
                                                              T_max=epochs * n_batches)
        targets = torch.from_numpy(labels)
        model.train()
        bar = tqdm(total=epochs * n_batches, desc="frame baseline", unit="step",
                   file=sys.stderr, disable=not progress)
        with bar:
            for epoch in range(epochs):
                for batch_idcs in np.array_split(rng.permutation(n), n_batches):
                    batch = torch.from_numpy(images[batch_idcs])  # (B, 3, S, S) uint8
                    flip_mask = torch.from_numpy(rng.random(len(batch_idcs)) < FLIP_PROB)
                    batch[flip_mask] = batch[flip_mask].flip(-1)
                    loss = F.cross_entropy(model(batch), targets[batch_idcs], weight=weights)
                    optimiser.zero_grad(set_to_none=True)
                    loss.backward()
                    optimiser.step()
                    schedule.step()
                    bar.update()
                    bar.set_postfix(epoch=epoch + 1, loss=f"{loss.item():.3f}")
    model.eval()
    return model


def predict(model: FrameClassifier, images: np.ndarray, *,
            batch_size: int = PREDICT_BATCH) -> np.ndarray:
    """(N, 3) class probabilities (CLASSES order) for (N, 3, S, S) uint8 images."""
    model.eval()
    out = np.empty((len(images), len(CLASSES)), dtype=np.float64)
    with _torch_runtime(), torch.inference_mode():
        for start in range(0, len(images), batch_size):
            batch = torch.from_numpy(images[start:start + batch_size])
            out[start:start + len(batch)] = model(batch).softmax(dim=1).double().numpy()
    return out


def frame_baseline_predictions(train_json: Path, test_json: Path, *, seed: int = 0,
                               epochs: int | None = None, progress: bool = True,
                               size: int = FRAME_SIZE) -> list[dict]:
    """Train on `train_json`'s samples, predict every sample of `test_json`:
    `{"id", "answers": {"decision": "<ActionWord>."}, "brake_probability": p_emergency}`,
    the predictions format the evaluation scores (no scenario/objects answers: no language)."""
    train = load_samples(train_json)
    if not train:
        raise ValueError(f"{train_json}: no training samples")
    test = load_samples(test_json)
    train_images = load_last_frames(train, Path(train_json).parent, size, progress=progress)
    model = train_classifier(train_images, _labels(train), seed=seed, epochs=epochs,
                             progress=progress)
    if not test:
        return []
    probs = predict(model, load_last_frames(test, Path(test_json).parent, size,
                                            progress=progress))  # (N, 3)
    return [{"id": sample.id,
             "answers": {"decision": f"{ACTION_WORDS[CLASSES[int(row.argmax())]]}."},
             "brake_probability": float(row[BRAKE_CLASS])}
            for sample, row in zip(test, probs, strict=True)]
