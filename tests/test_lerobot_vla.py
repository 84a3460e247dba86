"""The lerobot family on the VLA policies LeRobot can build offline (CI's second lane, Python 3.12).

SmolVLA is built for real, from random init, with ``vlm_model_name`` pointing at a folder the
test writes: a tiny SmolVLM (Idefics3-style) config, a WordLevel tokenizer made offline with the
``tokenizers`` library (SmolVLM's image special tokens included) and SmolVLM's image/video
processors, all saved with ``save_pretrained`` — nothing comes from the Hub. It then goes
through the CLI like the tiny ACT: LeRobot folder → init → fisher (the instruction tokenized by
the policy's own preprocessor) → finetune sambar → verify → export → ``from_pretrained``.

pi0 / pi0.5 have their sizes hard-coded (Gemma 2B + 300M, SigLIP so400m, a 257152-token vocab:
~3B parameters) and no config switch shrinks them; see docs/lerobot.md. The pi0 test here is
labelled as what it is: a pi0 shrunk by patching LeRobot's ``get_gemma_config`` and the
PaliGemma vision config *in the test only*, to check our family's code paths (loss, per-sample
loss, frozen parameters, export) on the real pi0 modelling code.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from sambar_artifacts.bundle import Bundle
from sambar_artifacts.policies.lerobot import lerobot_available

pytestmark = pytest.mark.lerobot

HAVE_LEROBOT = lerobot_available()
if not HAVE_LEROBOT and os.environ.get("SAMBAR_LEROBOT_LANE") == "1":
    raise RuntimeError("SAMBAR_LEROBOT_LANE=1 but lerobot does not import: the LeRobot lane must not skip its tests")
try:
    import transformers  # noqa: F401  (lerobot[smolvla] / lerobot[pi]: transformers>=5.4,<5.6)

    HAVE_TRANSFORMERS = True
except ImportError:
    HAVE_TRANSFORMERS = False
needs_vla = pytest.mark.skipif(
    not (HAVE_LEROBOT and HAVE_TRANSFORMERS),
    reason="SmolVLA/pi0 need lerobot with its smolvla/pi extras (transformers>=5.4,<5.6, num2words) in the LeRobot lane",
)

if HAVE_LEROBOT:
    from tests.test_lerobot import sambar, sambar_fails, write_lerobot_dataset


@pytest.fixture(autouse=True)
def _offline(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")


# --------------------------------------------------------------------------- tiny SmolVLM, offline

SPECIAL = ["<pad>", "<unk>", "<|im_start|>", "<end_of_utterance>", "<fake_token_around_image>", "<image>", "<global-img>"]
WORDS = ["do", "task", "0", "1", "2", "3", "pick", "place", "the", "red", "cube", "reach", "goal", "push", "open", "close"]


def tiny_vlm_folder(out: Path, *, image: int = 32) -> Path:
    """A SmolVLM config (2 text layers, 1 vision layer), tokenizer and processor, written offline."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import (
        PreTrainedTokenizerFast,
        SmolVLMConfig,
        SmolVLMImageProcessor,
        SmolVLMProcessor,
        SmolVLMVideoProcessor,
    )

    vocab = {t: i for i, t in enumerate(SPECIAL + WORDS)}
    tk = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tk.pre_tokenizer = pre_tokenizers.Whitespace()
    tok = PreTrainedTokenizerFast(
        tokenizer_object=tk, pad_token="<pad>", unk_token="<unk>", bos_token="<|im_start|>", eos_token="<end_of_utterance>",
        # the attributes SmolVLA reads (tokenizer.fake_image_token_id, .global_image_token_id)
        extra_special_tokens={"fake_image_token": "<fake_token_around_image>", "image_token": "<image>",
                              "end_of_utterance_token": "<end_of_utterance>", "global_image_token": "<global-img>"},
    )
    cfg = SmolVLMConfig(
        text_config={"model_type": "llama", "vocab_size": 32, "hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2,
                     "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": 8, "max_position_embeddings": 128, "pad_token_id": 0},
        vision_config={"model_type": "smolvlm_vision", "hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1,
                       "num_attention_heads": 2, "image_size": image, "patch_size": 8, "num_channels": 3},
        scale_factor=2, image_token_id=vocab["<image>"], pad_token_id=0,
    )
    out.mkdir(parents=True)
    cfg.save_pretrained(out)
    size = {"longest_edge": image}
    proc = SmolVLMProcessor(
        SmolVLMImageProcessor(size=size, max_image_size=size, do_image_splitting=False), tok,
        SmolVLMVideoProcessor(size=size, max_image_size=size), image_seq_len=(image // 8) ** 2 // 4,
    )
    proc.save_pretrained(out)
    return out


def policy_features(meta):
    from lerobot.configs.types import FeatureType, PolicyFeature

    inputs = {}
    for key, ft in meta.features.items():
        if key == "observation.state":
            inputs[key] = PolicyFeature(FeatureType.STATE, tuple(ft["shape"]))
        elif key.startswith("observation.images."):
            h, w, c = ft["shape"]
            inputs[key] = PolicyFeature(FeatureType.VISUAL, (c, h, w))
    return inputs, {"action": PolicyFeature(FeatureType.ACTION, tuple(meta.features["action"]["shape"]))}


def tiny_smolvla_folder(out: Path, dataset: Path, vlm: Path, **overrides) -> Path:
    """A random-init tiny SmolVLA (VLM from ``vlm``'s config, no weights loaded) saved by LeRobot."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    meta = LeRobotDatasetMetadata("local/test", root=dataset)
    inputs, outputs = policy_features(meta)
    kw = {
        "vlm_model_name": str(vlm), "load_vlm_weights": False, "num_vlm_layers": 2, "chunk_size": 4, "n_action_steps": 4, "max_state_dim": 8,
        "max_action_dim": 8, "resize_imgs_with_padding": (32, 32), "tokenizer_max_length": 12, "num_steps": 2, "device": "cpu",
    }
    kw.update(overrides)
    torch.manual_seed(0)
    cfg = SmolVLAConfig(input_features=inputs, output_features=outputs, **kw)
    policy = SmolVLAPolicy(cfg)
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


def smolvla_through_cli(tmp: Path, folder: Path, demos: Path, *, granularity: str = "batch", extra: tuple = ()) -> Path:
    tasks = tmp / "tasks.json"
    tasks.write_text(json.dumps([{"name": "base", "instruction": "do task 0"}]))
    sambar("init", folder, "--out", tmp / "b0", "--tasks", tasks)
    sambar("fisher", tmp / "b0", "--data", demos, "--out", tmp / "omega0.safetensors", "--batches", 2, "--batch-size", 3, "--granularity", granularity)
    sambar("init", folder, "--out", tmp / "b1", "--tasks", tasks, "--importance", tmp / "omega0.safetensors")
    sambar("finetune", tmp / "b1", "--data", demos, "--task", "new", "--instruction", "do task 1", "--out", tmp / "b2",
           "--steps", 2, "--batch-size", 3, "--fisher-batches", 2, "--lr", 1e-2, "--no-progress", *extra)
    assert "OK" in sambar("verify", tmp / "b2")
    sambar("export", tmp / "b2", "--out", tmp / "exported")
    return tmp / "b2"


# --------------------------------------------------------------------------- SmolVLA


@needs_vla
def test_tiny_smolvla_through_cli(tmp_path: Path) -> None:
    """SmolVLA (defaults: vision encoder frozen, train_expert_only) through every command, round trip strict."""
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    vlm = tiny_vlm_folder(tmp_path / "vlm")
    demos = write_lerobot_dataset(tmp_path / "demos", state_dim=4, act_dim=2, image=32, lengths=(6, 5))
    folder = tiny_smolvla_folder(tmp_path / "smolvla", demos, vlm)
    child = smolvla_through_cli(tmp_path, folder, demos)
    b = Bundle.load(child)
    prov = b.manifest.importance_provenance
    assert prov["loss"] == "lerobot-smolvla:flow-matching" and prov["task_count"] == 2

    exported = tmp_path / "exported"
    loaded = SmolVLAPolicy.from_pretrained(exported, strict=True)
    after = load_file(str(exported / "model.safetensors"))
    before = load_file(str(folder / "model.safetensors"))
    for k, v in loaded.state_dict().items():
        assert torch.equal(v, after[k]), k
    trainable = {k for k, p in loaded.named_parameters() if p.requires_grad}
    frozen = {k for k, p in loaded.named_parameters() if not p.requires_grad}
    # the whole VLM (vision tower, connector, text model) is frozen: no importance entry, unchanged
    assert any(k.startswith("model.vlm_with_expert.vlm.model.vision_model.") for k in frozen)
    assert set(b.importance) == trainable and not any(".vlm.model." in k for k in b.importance)
    assert all(torch.equal(before[k], after[k]) for k in frozen)
    assert any(not torch.equal(before[k], after[k]) for k in trainable)
    # the exported config still names the tokenizer / VLM folder, which resolves here
    cfg = json.loads((exported / "config.json").read_text())
    assert cfg["vlm_model_name"] == str(tmp_path / "vlm")
    pre, post = make_pre_post_processors(loaded.config, pretrained_path=str(exported))
    obs = pre({"observation.state": torch.randn(2, 4), "observation.images.top": torch.rand(2, 3, 32, 32), "task": ["pick the red cube", "push"]})
    assert obs["observation.language.tokens"].shape[0] == 2
    assert post(loaded.predict_action_chunk(obs)).shape == (2, 4, 2)
    # without the VLM folder the policy cannot be built offline: one line naming what is missing
    shutil.rmtree(vlm)
    out = sambar_fails("init", folder, "--out", tmp_path / "b-missing")
    assert "vlm_model_name" in out and "hf download" in out and not (tmp_path / "b-missing").exists()


def write_vla_dataset(root: Path, tasks: list[str], lengths=(6, 5, 6), seed: int = 0) -> Path:
    """A LeRobot-written set (state 4, action 2, a 32×32 camera) whose instructions differ in length."""
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    feats = {"observation.state": {"dtype": "float32", "shape": (4,), "names": None}, "action": {"dtype": "float32", "shape": (2,), "names": None},
             "observation.images.top": {"dtype": "image", "shape": (32, 32, 3), "names": ["height", "width", "channel"]}}
    ds = LeRobotDataset.create(repo_id="local/test", fps=10, features=feats, root=root, use_videos=False, robot_type="sawyer")
    rng = np.random.default_rng(seed)
    for e, n in enumerate(lengths):
        for _ in range(n):
            ds.add_frame({"observation.state": rng.normal(size=4).astype(np.float32), "action": rng.uniform(-1, 1, size=2).astype(np.float32),
                          "observation.images.top": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8), "task": tasks[e % len(tasks)]})
        ds.save_episode()
    ds.finalize()
    return root


@needs_vla
def test_smolvla_vlm_trainable_bf16_checkpoint(tmp_path: Path) -> None:
    """train_expert_only=False (the text model trains, the vision tower stays frozen), weights stored in bf16.

    Per-sample Fisher (reduction="none"), minibatches gathered in 2 parts although the tokenizer
    pads to the longest instruction, Ω reproducible under the seed, frozen parts exported in bf16.
    """
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from safetensors.torch import save_file

    from sambar_artifacts.data import load_demos
    from sambar_artifacts.policies.loading import load_policy

    vlm = tiny_vlm_folder(tmp_path / "vlm")
    demos = write_vla_dataset(tmp_path / "demos", ["push", "pick the red cube", "do task 1"])
    folder = tiny_smolvla_folder(tmp_path / "smolvla", demos, vlm, train_expert_only=False)
    w = load_file(str(folder / "model.safetensors"))
    save_file({k: v.to(torch.bfloat16) for k, v in w.items()}, str(folder / "model.safetensors"), metadata={"format": "pt"})
    stored = load_file(str(folder / "model.safetensors"))

    tasks = tmp_path / "tasks.json"
    tasks.write_text(json.dumps([{"name": "base", "instruction": "push"}]))
    sambar("init", folder, "--out", tmp_path / "b0", "--tasks", tasks)
    family, model = load_policy(Bundle.load(tmp_path / "b0"))
    frozen = {k for k, p in model.named_parameters() if not p.requires_grad}
    trainable = {k for k, p in model.named_parameters() if p.requires_grad}
    assert any(".vision_model." in k for k in frozen) and not any(".vision_model." in k for k in trainable)
    assert any(".text_model.layers.0." in k for k in trainable)  # the VLM's text model trains now
    params = dict(model.named_parameters())
    assert {p.dtype for p in params.values()} == {torch.float32}  # bf16 weights load into fp32 (exact)
    assert Bundle.load(tmp_path / "b0").policy["config"]["lerobot"]["frozen_dtypes"] == {"bfloat16": sorted(frozen)}

    # language: instructions of 1, 4 and 3 tokens; the minibatch is padded to tokenizer_max_length
    batch = family.batches(model, load_demos(demos))[torch.tensor([0, 7, 12])]
    assert batch["observation.language.tokens"].shape == (3, 12)
    assert batch["observation.language.attention_mask"].sum(1).tolist() == [1, 4, 3]
    # ... which changes no loss: the same noise and time on the unpadded (longest) batch
    lens = int(batch["observation.language.attention_mask"].sum(1).max())
    short = {**batch, "observation.language.tokens": batch["observation.language.tokens"][:, :lens],
             "observation.language.attention_mask": batch["observation.language.attention_mask"][:, :lens]}
    noise, time = torch.randn(3, 4, 8), torch.rand(3)
    model.train()
    torch.testing.assert_close(model.forward(dict(batch), noise=noise, time=time)[0], model.forward(short, noise=noise, time=time)[0])

    fisher = ("fisher", tmp_path / "b0", "--data", demos, "--batches", 2, "--batch-size", 4, "--granularity", "sample", "--num-workers", 2)
    sambar(*fisher, "--out", tmp_path / "o1.safetensors")
    sambar(*fisher, "--out", tmp_path / "o2.safetensors")
    o1, o2 = load_file(str(tmp_path / "o1.safetensors")), load_file(str(tmp_path / "o2.safetensors"))
    assert set(o1) == trainable and all(torch.equal(o1[k], o2[k]) for k in o1)
    assert all(v.dtype == torch.float32 for v in o1.values())
    assert float(o1["model.vlm_with_expert.vlm.model.text_model.embed_tokens.weight"].sum()) > 0  # the instruction's tokens got gradients

    sambar("init", folder, "--out", tmp_path / "b1", "--tasks", tasks, "--importance", tmp_path / "o1.safetensors")
    sambar("finetune", tmp_path / "b1", "--data", demos, "--task", "new", "--instruction", "do task 1", "--out", tmp_path / "b2",
           "--steps", 2, "--batch-size", 4, "--fisher-batches", 1, "--lr", 1e-2, "--no-progress", "--granularity", "sample", "--num-workers", 2)
    assert "OK" in sambar("verify", tmp_path / "b2")
    sambar("export", tmp_path / "b2", "--out", tmp_path / "exported")
    out = load_file(str(tmp_path / "exported" / "model.safetensors"))
    for k in frozen:  # frozen parts: bit-identical, still bf16
        assert out[k].dtype == torch.bfloat16 and torch.equal(out[k], stored[k]), k
    assert all(out[k].dtype == torch.float32 for k in trainable)  # trained in fp32, exported in fp32
    assert any(not torch.equal(out[k].to(torch.bfloat16), stored[k]) for k in trainable)
    loaded = SmolVLAPolicy.from_pretrained(tmp_path / "exported", strict=True)
    sd = loaded.state_dict()
    assert all(torch.equal(sd[k].to(out[k].dtype), out[k]) for k in trainable)

    # acting: the instruction reaches the policy through its own tokenizer, per env slot
    actor = family.actor(model, 2)
    obs = {"observation.state": torch.randn(2, 4).numpy(), "observation.images.top": (torch.rand(2, 32, 32, 3) * 255).byte().numpy()}
    assert actor.select_action(obs, ["push", "pick the red cube"]).shape == (2, 2)

    # minibatches gathered in parts: LeRobot's processor steps keep their transition on self, so
    # the parts take turns in the preprocessor (without that, ~7 % of these came out mixed up)
    from sambar_artifacts.hardware import gather_parallel

    data = family.batches(model, load_demos(demos))
    idx = torch.arange(len(data))
    whole = data[idx]
    for _ in range(100):
        parts = gather_parallel(data, idx, 2)
        assert all(torch.equal(parts[k], whole[k]) for k in whole)


# --------------------------------------------------------------------------- pi0 / pi0.5, shrunk by patching (test only)

TINY_VOCAB = len(SPECIAL) + len(WORDS)
TINY_GEMMA = {"width": 32, "depth": 1, "mlp_dim": 64, "num_heads": 8, "num_kv_heads": 1, "head_dim": 4}  # 8 heads: hard-coded in LeRobot


@pytest.fixture
def shrunk_pi(monkeypatch, tmp_path):
    """PATCHES LEROBOT INTERNALS, in this test only (never in the library): a pi0/pi0.5 small enough for this CPU.

    LeRobot 0.6.1 has no config switch below 1.8 B parameters: ``get_gemma_config`` knows only
    gemma_300m/gemma_2b and ``PaliGemmaWithExpertModel`` fixes the SigLIP tower (4304 wide,
    projection 2048) and the 257152-token vocabulary. Patched: ``get_gemma_config`` (a 1-layer
    Gemma of width 32), the configs the PaliGemma and Gemma-expert constructors receive (vision:
    1 layer of width 16, patch 8, projection = text width; vocabulary: the tiny tokenizer's), and,
    while the test makes the checkpoint, the PaliGemma tokenizer name LeRobot's processor
    factory hard-codes (``google/paligemma-3b-pt-224``) → the local tiny tokenizer. The saved
    preprocessor then names the local tokenizer, as a user's would.
    """
    import lerobot.policies.pi0.modeling_pi0 as m0
    import lerobot.policies.pi05.modeling_pi05 as m05
    import lerobot.processor.tokenizer_processor as tp
    from transformers import AutoTokenizer

    tok = tiny_vlm_folder(tmp_path / "tokenizer")
    for mod in (m0, m05):
        orig_vlm, orig_expert = mod.PaliGemmaForConditionalGenerationWithPiGemma, mod.PiGemmaForCausalLM

        def tiny_paligemma(config, _orig=orig_vlm):
            vc = config.vision_config
            vc.hidden_size, vc.intermediate_size, vc.num_hidden_layers, vc.num_attention_heads, vc.patch_size = 16, 32, 1, 2, 8
            vc.projection_dim = config.text_config.hidden_size
            config.text_config.vocab_size = TINY_VOCAB
            return _orig(config=config)

        def tiny_expert(config, _orig=orig_expert):
            config.vocab_size = TINY_VOCAB
            return _orig(config=config)

        monkeypatch.setattr(mod, "get_gemma_config", lambda variant, _m=mod: _m.GemmaConfig(**TINY_GEMMA))
        monkeypatch.setattr(mod, "PaliGemmaForConditionalGenerationWithPiGemma", tiny_paligemma)
        monkeypatch.setattr(mod, "PiGemmaForCausalLM", tiny_expert)

    class LocalTokenizer:
        @staticmethod
        def from_pretrained(name, *args, **kwargs):
            return AutoTokenizer.from_pretrained(str(tok) if name == "google/paligemma-3b-pt-224" else name, *args, **kwargs)

    return tok, lambda: monkeypatch.setattr(tp, "AutoTokenizer", LocalTokenizer), lambda: monkeypatch.setattr(tp, "AutoTokenizer", AutoTokenizer)


def tiny_pi_folder(out: Path, dataset: Path, shrunk, policy: str, **overrides) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import (
        get_policy_class,
        make_policy_config,
        make_pre_post_processors,
    )

    tok, patch_tokenizer, unpatch_tokenizer = shrunk
    meta = LeRobotDatasetMetadata("local/test", root=dataset)
    inputs, outputs = policy_features(meta)
    torch.manual_seed(0)
    cfg = make_policy_config(policy, input_features=inputs, output_features=outputs, device="cpu", image_resolution=(32, 32), chunk_size=4,
                             n_action_steps=4, max_state_dim=8, max_action_dim=8, tokenizer_max_length=16, num_inference_steps=2, **overrides)
    model = get_policy_class(policy)(cfg)
    patch_tokenizer()
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    unpatch_tokenizer()
    model.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    pipe = json.loads((out / "policy_preprocessor.json").read_text())
    for step in pipe["steps"]:
        if "tokenizer_name" in step.get("config", {}):
            step["config"]["tokenizer_name"] = str(tok)  # what a user without the Hub does: a local tokenizer folder
    (out / "policy_preprocessor.json").write_text(json.dumps(pipe, indent=2))
    return out


@needs_vla
@pytest.mark.parametrize(("policy", "overrides", "granularity"), [
    ("pi0", {"freeze_vision_encoder": True, "dtype": "bfloat16"}, "batch"),
    ("pi05", {"train_expert_only": True}, "sample"),
])
def test_shrunk_pi_through_cli(tmp_path: Path, shrunk_pi, policy: str, overrides: dict, granularity: str) -> None:
    """pi0 / pi0.5 code paths of the family on a PATCHED, shrunk model: loss, per-sample loss, frozen parameters, export."""
    from lerobot.policies.factory import get_policy_class

    demos = write_vla_dataset(tmp_path / "demos", ["push", "pick the red cube"], lengths=(5, 5))
    folder = tiny_pi_folder(tmp_path / policy, demos, shrunk_pi, policy, **overrides)
    stored = {str(v.dtype) for v in load_file(str(folder / "model.safetensors")).values()}
    assert stored == ({"torch.bfloat16", "torch.float32"} if overrides.get("dtype") == "bfloat16" else {"torch.float32"})
    import time

    t0 = time.perf_counter()
    # the set holds neither "do task 0" nor "do task 1": the task check (issue 26 item 7) says so, on purpose here
    child = smolvla_through_cli(tmp_path, folder, demos, granularity=granularity, extra=("--allow-task-mismatch",))
    print(f"{policy}: {sum(p.numel() for p in get_policy_class(policy).from_pretrained(folder).parameters())} parameters, CLI {time.perf_counter() - t0:.1f} s")
    b = Bundle.load(child)
    assert b.manifest.importance_provenance["loss"] == f"lerobot-{policy}:flow-matching"
    exported = tmp_path / "exported"
    loaded = get_policy_class(policy).from_pretrained(exported, strict=True)
    before, after = load_file(str(folder / "model.safetensors")), load_file(str(exported / "model.safetensors"))
    trainable = {k for k, p in loaded.named_parameters() if p.requires_grad}
    frozen = {k for k, p in loaded.named_parameters() if not p.requires_grad}
    vision = {k for k in before if ".vision_tower." in k}
    assert vision and vision <= frozen and set(b.importance) == trainable
    if overrides.get("train_expert_only"):
        assert not any(".paligemma." in k for k in b.importance)
    for k in frozen:  # unchanged, and in the checkpoint's dtype
        assert after[k].dtype == before[k].dtype and torch.equal(after[k], before[k]), k
    assert all(after[k].dtype == torch.float32 for k in trainable)  # trained in float32 even where LeRobot built bf16
    assert any(not torch.equal(after[k].float(), before[k].float()) for k in trainable)
