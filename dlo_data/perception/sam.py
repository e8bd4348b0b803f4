"""SAM-style segmentation backends loading a user's local checkpoint (no hub access at run time).

- `sam2-transformers`: `transformers.Sam2Model` from a folder (config.json + model.safetensors),
  prompted with points along the classical mask's centreline and its bounding box.
- `sam3-transformers`: `transformers.Sam3Model` + its tokenizer from a folder, prompted with the
  text (default "rope"); the classical mask's box is added when torchvision is installed (SAM 3's
  box encoder needs `torchvision.ops.roi_align`).
- `sam2`: Meta's `sam2` package, `build_sam2(config, checkpoint.pt)` + `SAM2ImagePredictor`.

Preprocessing is done here with OpenCV (resize to the model's square input, normalise with the
folder's preprocessor_config.json or the model family's defaults), so the image processors'
torchvision dependency is not needed. torch/transformers/sam2 are imported only when a SAM
backend is chosen. A missing or wrong checkpoint raises PerceptionError naming the expected file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from dlo_data.perception._deps import require
from dlo_data.perception.camera import CameraModel
from dlo_data.perception.errors import PerceptionError
from dlo_data.perception.profile import PerceptionProfile
from dlo_data.perception.segment import ClassicalSegmenter, Segmentation

_WEIGHT_FILES = ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin")
_DEFAULTS = {  # input size, mean, std of each family's image processor
    "sam2": (1024, (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)),
    "sam3": (1008, (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)),
}
_HUB_NAMES = {"sam2": "facebook/sam2.1-hiera-tiny", "sam3": "facebook/sam3"}


def make_sam_segmenter(profile: PerceptionProfile):
    backend = profile.segmentation.backend
    if backend == "sam2-transformers":
        return TransformersSamSegmenter(profile, family="sam2")
    if backend == "sam3-transformers":
        return TransformersSamSegmenter(profile, family="sam3")
    if backend == "sam2":
        return Sam2PackageSegmenter(profile)
    raise PerceptionError(f"unknown SAM backend {backend!r}", file=profile.path or None)


def resolve_checkpoint(profile: PerceptionProfile) -> Path:
    """The checkpoint path: absolute, relative to the working directory, or to the profile."""
    ck = profile.segmentation.checkpoint
    if not ck:
        raise PerceptionError(
            f"backend {profile.segmentation.backend!r} needs segmentation.checkpoint (a local "
            "folder or file); none is set", file=profile.path or None)
    p = Path(os.path.expanduser(ck))
    if not p.is_absolute() and not p.exists() and profile.path:
        alt = Path(profile.path).parent / p
        if alt.exists():
            return alt
    return p


def check_transformers_folder(path: Path, family: str) -> dict[str, Any]:
    """config.json of a transformers checkpoint folder of the right family, or a clear error."""
    expect = (f"a folder with config.json and model.safetensors, as written by "
              f"{'Sam2Model' if family == 'sam2' else 'Sam3Model'}.save_pretrained() or "
              f"downloaded from the hub ({_HUB_NAMES[family]})")
    if path.is_file():
        hint = " (a Meta .pt checkpoint: use backend 'sam2' with segmentation.config)" \
            if path.suffix in (".pt", ".pth") else ""
        raise PerceptionError(f"checkpoint is a file; expected {expect}{hint}", file=str(path))
    if not path.is_dir():
        raise PerceptionError(f"checkpoint not found; expected {expect}", file=str(path))
    cfg_file = path / "config.json"
    if not cfg_file.exists():
        raise PerceptionError(f"checkpoint folder has no config.json; expected {expect}",
                              file=str(path))
    if not any((path / w).exists() for w in _WEIGHT_FILES):
        raise PerceptionError(
            f"checkpoint folder has no weights (expected {path / _WEIGHT_FILES[0]})",
            file=str(path))
    try:
        cfg = json.loads(cfg_file.read_text())
    except json.JSONDecodeError as e:
        raise PerceptionError(f"config.json is not valid JSON: {e}", file=str(cfg_file)) from None
    mtype = str(cfg.get("model_type", ""))
    if mtype != family:
        raise PerceptionError(
            f"checkpoint is a {mtype or 'unknown'!r} model; backend "
            f"'{family}-transformers' needs model_type {family!r}", file=str(cfg_file))
    return cfg


def _preprocess(color: np.ndarray, size: int, mean, std) -> np.ndarray:
    cv2 = require("cv2", "opencv-python-headless")
    x = cv2.resize(color, (size, size), interpolation=cv2.INTER_LINEAR).astype(np.float32) / 255
    x = (x - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return x.transpose(2, 0, 1)[None]


def _prompt_points(seed: Segmentation, profile: PerceptionProfile, k: int = 8) -> np.ndarray:
    """k points (u, v) spread along the classical centreline (mask pixels if it has none)."""
    from dlo_data.perception.centreline import trace_centreline

    line = trace_centreline(seed.mask, profile.centreline)
    pts = line.points
    if len(pts) < k:
        v, u = np.nonzero(seed.mask)
        pts = np.column_stack([u, v]).astype(np.float64)
    if not len(pts):
        return np.zeros((0, 2))
    idx = np.linspace(0, len(pts) - 1, k + 2)[1:-1].round().astype(int)
    return pts[idx]


def _box(mask: np.ndarray) -> np.ndarray | None:
    v, u = np.nonzero(mask)
    if not len(v):
        return None
    return np.array([u.min(), v.min(), u.max() + 1, v.max() + 1], dtype=np.float64)


class TransformersSamSegmenter:
    """SAM 2 / SAM 3 through transformers; the classical mask seeds the prompts."""

    def __init__(self, profile: PerceptionProfile, family: str) -> None:
        self.profile, self.family = profile, family
        self.name = f"{family}-transformers"
        spec = profile.segmentation
        path = resolve_checkpoint(profile)
        cfg = check_transformers_folder(path, family)
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        self.torch = require("torch", "torch", extra="sam")
        tf = require("transformers", "transformers", extra="sam")
        model_cls = getattr(tf, "Sam2Model" if family == "sam2" else "Sam3Model", None)
        if model_cls is None:
            raise PerceptionError(
                f"installed transformers {tf.__version__} has no "
                f"{'Sam2Model' if family == 'sam2' else 'Sam3Model'}; upgrade transformers")
        try:
            self.model = model_cls.from_pretrained(str(path), local_files_only=True).eval()
        except (OSError, ValueError, RuntimeError) as e:
            raise PerceptionError(f"cannot load the {family} checkpoint: {e}",
                                  file=str(path)) from None
        self.model.to(spec.device)
        self.device = spec.device
        size, mean, std = _DEFAULTS[family]
        if family == "sam2":
            size = int(cfg.get("vision_config", {}).get("backbone_config", {}).get(
                "image_size", [size])[0])
        else:
            size = int(cfg.get("vision_config", {}).get("backbone_config", {}).get(
                "image_size", size))
        pre = path / "preprocessor_config.json"
        if pre.exists():
            p = json.loads(pre.read_text())
            mean, std = p.get("image_mean", mean), p.get("image_std", std)
        self.size, self.mean, self.std = size, mean, std
        self.tokenizer = None
        if family == "sam3":
            try:
                self.tokenizer = tf.AutoTokenizer.from_pretrained(str(path), local_files_only=True)
            except (OSError, ValueError) as e:
                raise PerceptionError(
                    f"SAM 3 checkpoint folder has no usable tokenizer (expected tokenizer.json "
                    f"or vocab.json + merges.txt next to config.json): {e}", file=str(path)
                ) from None
        self.seed = ClassicalSegmenter(profile)

    def _masks_to_image(self, logits, shape: tuple[int, int]) -> np.ndarray:
        F = self.torch.nn.functional
        up = F.interpolate(logits.float(), size=shape, mode="bilinear", align_corners=False)
        return up.cpu().numpy()

    def segment(self, color: np.ndarray, depth: np.ndarray | None = None,
                camera: CameraModel | None = None) -> Segmentation:
        torch = self.torch
        H, W = color.shape[:2]
        seed = self.seed.segment(color, depth, camera)
        pixel_values = torch.from_numpy(_preprocess(color, self.size, self.mean, self.std))
        pixel_values = pixel_values.to(self.device)
        sx, sy = self.size / W, self.size / H
        info: dict[str, Any] = {"seed_area": seed.area_px}
        with torch.no_grad():
            if self.family == "sam2":
                pts = _prompt_points(seed, self.profile)
                kw: dict[str, Any] = {}
                if len(pts):
                    scaled = pts * np.array([sx, sy])
                    kw["input_points"] = torch.tensor(scaled[None, None], dtype=torch.float32)
                    kw["input_labels"] = torch.ones((1, 1, len(pts)), dtype=torch.long)
                    box = _box(seed.mask)
                    kw["input_boxes"] = torch.tensor(
                        (box * np.array([sx, sy, sx, sy]))[None, None], dtype=torch.float32)
                out = self.model(pixel_values=pixel_values, multimask_output=False,
                                 **{k: v.to(self.device) for k, v in kw.items()})
                logits = out.pred_masks[:, 0]  # (1, 1, h, w)
                score = float(out.iou_scores.reshape(-1)[0].clamp(0, 1))
                mask = self._masks_to_image(logits, (H, W))[0, 0] > 0
                info["prompts"] = int(len(pts))
            else:
                tok = self.tokenizer(
                    [self.profile.segmentation.prompt], padding="max_length", truncation=True,
                    max_length=min(32, int(self.model.config.text_config.max_position_embeddings)),
                    return_tensors="pt")
                kw = {"input_ids": tok["input_ids"], "attention_mask": tok["attention_mask"]}
                box = _box(seed.mask)
                if box is not None and _has_torchvision():
                    cx, cy = (box[0] + box[2]) / 2 / W, (box[1] + box[3]) / 2 / H
                    bw, bh = (box[2] - box[0]) / W, (box[3] - box[1]) / H
                    kw["input_boxes"] = torch.tensor([[[cx, cy, bw, bh]]], dtype=torch.float32)
                    kw["input_boxes_labels"] = torch.ones((1, 1), dtype=torch.long)
                out = self.model(pixel_values=pixel_values,
                                 **{k: v.to(self.device) for k, v in kw.items()})
                scores = torch.sigmoid(out.pred_logits[0])
                if getattr(out, "presence_logits", None) is not None:
                    scores = scores * torch.sigmoid(out.presence_logits[0, 0])
                keep = scores > 0.3
                if not bool(keep.any()):
                    keep = scores >= scores.max()
                masks = self._masks_to_image(out.pred_masks[:, keep], (H, W))[0] > 0
                mask = masks.any(axis=0)
                score = float(scores.max())
                info["instances"] = int(keep.sum())
        mask = _largest_pieces(mask)
        return Segmentation(mask=mask, score=score, backend=self.name,
                            n_components=int(_count_components(mask)), area_px=int(mask.sum()),
                            info=info)


class Sam2PackageSegmenter:
    """Meta's `sam2` package with a .pt checkpoint and its model config (CPU or CUDA)."""

    name = "sam2"

    def __init__(self, profile: PerceptionProfile) -> None:
        self.profile = profile
        spec = profile.segmentation
        path = resolve_checkpoint(profile)
        if not path.is_file():
            raise PerceptionError(
                "checkpoint not found; backend 'sam2' expects Meta's checkpoint file, e.g. "
                "sam2.1_hiera_tiny.pt, plus segmentation.config "
                "(e.g. configs/sam2.1/sam2.1_hiera_t.yaml)", file=str(path))
        if not spec.config:
            raise PerceptionError("backend 'sam2' needs segmentation.config, e.g. "
                                  "configs/sam2.1/sam2.1_hiera_t.yaml", file=profile.path or None)
        build = require("sam2.build_sam", "sam2", extra="sam")
        pred = require("sam2.sam2_image_predictor", "sam2", extra="sam")
        try:
            model = build.build_sam2(spec.config, str(path), device=spec.device)
        except (RuntimeError, KeyError, ValueError, OSError) as e:
            raise PerceptionError(f"cannot load the sam2 checkpoint: {e}", file=str(path)) from None
        self.predictor = pred.SAM2ImagePredictor(model)
        self.seed = ClassicalSegmenter(profile)

    def segment(self, color: np.ndarray, depth: np.ndarray | None = None,
                camera: CameraModel | None = None) -> Segmentation:
        seed = self.seed.segment(color, depth, camera)
        pts = _prompt_points(seed, self.profile)
        self.predictor.set_image(color)
        masks, scores, _ = self.predictor.predict(
            point_coords=pts if len(pts) else None,
            point_labels=np.ones(len(pts)) if len(pts) else None,
            box=_box(seed.mask), multimask_output=False)
        mask = _largest_pieces(np.asarray(masks[0]) > 0)
        return Segmentation(mask=mask, score=float(np.clip(scores[0], 0, 1)), backend=self.name,
                            n_components=int(_count_components(mask)), area_px=int(mask.sum()))


def _has_torchvision() -> bool:
    try:
        import torchvision  # noqa: F401
    except ImportError:
        return False
    return True


def _count_components(mask: np.ndarray) -> int:
    cv2 = require("cv2", "opencv-python-headless")
    return int(cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)[0] - 1)


def _largest_pieces(mask: np.ndarray, share: float = 0.25) -> np.ndarray:
    """The largest component plus any at least `share` of its size (a rope cut by occlusion)."""
    cv2 = require("cv2", "opencv-python-headless")
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return mask.astype(bool)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.flatnonzero(areas >= share * areas.max()) + 1
    return np.isin(labels, keep)
