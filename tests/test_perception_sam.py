"""SAM adapters: real wiring with tiny randomly initialised models of the same transformers
classes, saved to a local folder and loaded through the profile (no download, no hub)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dlo_data.perception import CameraModel, Perceiver, PerceptionError, PerceptionProfile
from dlo_data.perception.render import render
from dlo_data.perception.synthetic import random_rope

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")


def _profile(tmp_path: Path, backend: str, checkpoint: Path | str) -> PerceptionProfile:
    p = tmp_path / f"{backend}.toml"
    p.write_text(f'[profile]\nname = "t"\n[segmentation]\nbackend = "{backend}"\n'
                 f'checkpoint = "{checkpoint}"\n')
    return PerceptionProfile.load(p)


def _tiny_sam2(folder: Path) -> Path:
    if not hasattr(transformers, "Sam2Model"):
        pytest.skip("transformers has no Sam2Model")
    from transformers.models.sam2 import configuration_sam2 as c

    S = 128
    bb = c.Sam2HieraDetConfig(
        hidden_size=16, num_attention_heads=1, image_size=[S, S], blocks_per_stage=[1, 1, 2, 1],
        embed_dim_per_stage=[16, 32, 64, 128], num_attention_heads_per_stage=[1, 1, 1, 1],
        window_size_per_stage=[4, 4, 4, 4], global_attention_blocks=[3],
        window_positional_embedding_background_size=[2, 2])
    vc = c.Sam2VisionConfig(backbone_config=bb, backbone_channel_list=[128, 64, 32, 16],
                            backbone_feature_sizes=[[S // 4] * 2, [S // 8] * 2, [S // 16] * 2],
                            fpn_hidden_size=32)
    cfg = c.Sam2Config(
        vision_config=vc, prompt_encoder_config=c.Sam2PromptEncoderConfig(
            hidden_size=32, image_size=S, patch_size=16),
        mask_decoder_config=c.Sam2MaskDecoderConfig(
            hidden_size=32, mlp_dim=64, num_attention_heads=2, iou_head_hidden_dim=32))
    torch.manual_seed(0)
    transformers.Sam2Model(cfg).save_pretrained(folder)
    return folder


def _tiny_sam3(folder: Path) -> Path:
    if not hasattr(transformers, "Sam3Model"):
        pytest.skip("transformers has no Sam3Model")
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers.models.sam3 import configuration_sam3 as c

    S = 56
    vit = c.Sam3ViTConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                          num_attention_heads=2, image_size=S, patch_size=14, window_size=2,
                          global_attn_indexes=[1], pretrain_image_size=28)
    vc = c.Sam3VisionConfig(backbone_config=vit, fpn_hidden_size=32,
                            backbone_feature_sizes=[[16, 16], [8, 8], [4, 4]])
    tc = transformers.CLIPTextConfig(vocab_size=8, hidden_size=32, intermediate_size=64,
                                     num_hidden_layers=1, num_attention_heads=2,
                                     max_position_embeddings=8, projection_dim=32,
                                     bos_token_id=1, eos_token_id=2, pad_token_id=0)
    small = dict(hidden_size=32, num_attention_heads=2, intermediate_size=64)
    cfg = c.Sam3Config(
        vision_config=vc, text_config=tc,
        geometry_encoder_config=c.Sam3GeometryEncoderConfig(num_layers=1, **small),
        detr_encoder_config=c.Sam3DETREncoderConfig(num_layers=1, **small),
        detr_decoder_config=c.Sam3DETRDecoderConfig(num_layers=1, num_queries=4, **small),
        mask_decoder_config=c.Sam3MaskDecoderConfig(hidden_size=32, num_attention_heads=2))
    torch.manual_seed(0)
    transformers.Sam3Model(cfg).save_pretrained(folder)
    vocab = {"<pad>": 0, "<|startoftext|>": 1, "<|endoftext|>": 2, "<unk>": 3, "rope": 4}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    fast = transformers.PreTrainedTokenizerFast(
        tokenizer_object=tok, unk_token="<unk>", pad_token="<pad>",
        bos_token="<|startoftext|>", eos_token="<|endoftext|>")
    fast.save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def frame():
    cam = CameraModel.preset("d435")
    r = random_rope(np.random.default_rng(5), loop=False, lift=False)
    return render(r.state, cam, seed=1), cam


def test_sam2_transformers_adapter_runs_a_local_checkpoint(tmp_path, frame):
    ck = _tiny_sam2(tmp_path / "sam2-tiny")
    perceiver = Perceiver(_profile(tmp_path, "sam2-transformers", ck))
    assert type(perceiver.segmenter.model).__name__ == "Sam2Model"
    f, cam = frame
    res = perceiver.perceive(f.color, f.depth, cam)
    assert res.quality.backend == "sam2-transformers"
    assert res.mask.shape == f.depth.shape and res.mask.dtype == bool
    assert res.points.shape == (70, 3) and res.points.dtype == np.float32
    assert 0.0 <= res.quality.backend_score <= 1.0
    assert res.quality.status in ("ok", "warn", "fail")  # random weights: any verdict, no crash


def test_sam3_transformers_adapter_runs_text_prompt(tmp_path, frame):
    ck = _tiny_sam3(tmp_path / "sam3-tiny")
    perceiver = Perceiver(_profile(tmp_path, "sam3-transformers", ck))
    assert type(perceiver.segmenter.model).__name__ == "Sam3Model"
    f, cam = frame
    seg = perceiver.segmenter.segment(f.color, f.depth, cam)
    assert seg.mask.shape == f.depth.shape
    assert seg.backend == "sam3-transformers" and seg.info["instances"] >= 1


def test_missing_checkpoint_names_the_expected_files(tmp_path):
    missing = tmp_path / "nowhere" / "sam2.1-hiera-tiny"
    with pytest.raises(PerceptionError) as e:
        Perceiver(_profile(tmp_path, "sam2-transformers", missing))
    msg = str(e.value)
    assert str(missing) in msg and "config.json" in msg and "model.safetensors" in msg


def test_folder_without_weights_names_the_weight_file(tmp_path):
    ck = tmp_path / "empty"
    ck.mkdir()
    (ck / "config.json").write_text('{"model_type": "sam2"}')
    with pytest.raises(PerceptionError, match="model.safetensors"):
        Perceiver(_profile(tmp_path, "sam2-transformers", ck))


def test_wrong_family_checkpoint_is_refused(tmp_path):
    ck = _tiny_sam2(tmp_path / "sam2-tiny")
    with pytest.raises(PerceptionError, match="model_type 'sam3'"):
        Perceiver(_profile(tmp_path, "sam3-transformers", ck))


def test_meta_pt_file_for_transformers_backend_points_to_sam2_backend(tmp_path):
    pt = tmp_path / "sam2.1_hiera_tiny.pt"
    pt.write_bytes(b"\x80\x02not really")
    with pytest.raises(PerceptionError, match="backend 'sam2'"):
        Perceiver(_profile(tmp_path, "sam2-transformers", pt))


def test_sam2_package_backend_needs_its_checkpoint_file(tmp_path):
    with pytest.raises(PerceptionError, match=r"sam2\.1_hiera_tiny\.pt"):
        Perceiver(_profile(tmp_path, "sam2", tmp_path / "missing.pt"))


def test_import_dlo_data_perception_stays_light():
    code = ("import sys, dlo_data, dlo_data.perception as p; p.PerceptionProfile.load('default');"
            "print(sorted(m for m in ('cv2', 'skimage', 'torch', 'transformers') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
