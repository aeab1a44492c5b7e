"""A pretrained vision-language model as the policy's backbone (`model.backbone: hf:REPO@REV`).

Same contract as `ConvBackbone`: images [B, V, S, S, 3] uint8, the instruction (here its
TEXT, one string per sample), proprio state [B, state_dim] -> H [B, L, d_model], with the
key padding mask [B, L] (True at the padded positions of shorter prompts). Each view is
one image of the prompt, the instruction follows; the VLM's hidden states at `model.vlm_layer`
are projected to d_model and the state is appended as one token, as ConvBackbone appends it.

Families (transformers' own classes, through AutoProcessor / AutoModel): SmolVLM / SmolVLM2
and Idefics3, Qwen2.5-VL and Qwen3-VL, PaliGemma. `model.vlm_train`: `frozen` (no gradient
into the VLM), `full`, or `lora` (peft adapters on the attention projections).

Weights: `hf:REPO[@REV]` comes through huggingface_hub's cache (HF_HUB_OFFLINE honoured) and
is recorded as the commit it resolved to; a local folder is recorded with a sha256 over its
config, tokenizer and weight files. A checkpoint holds only what training changed (nothing
of a frozen VLM, the adapters of a LoRA one, everything of a full one); the rest is loaded
again from that recorded reference, which must still match.
"""
from __future__ import annotations

import hashlib
import logging
from contextlib import contextmanager
from pathlib import Path

import torch
from torch import nn

from wp_data.core.errors import UserError
from wp_data.core.outputs import sha256_file

# files that decide what the VLM computes (weights, configs, tokenizer, processor, templates)
WEIGHT_FILES = ("*.json", "*.safetensors", "*.model", "*.txt", "*.jinja")
LORA_TARGETS = ["q_proj", "k_proj", "v_proj", "o_proj"]   # attention projections, named so in every family
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}
# a tokenizer alone (pi0.5's model.backbone: its VLM is inside the pretrained policy, only the words are not)
TOKENIZER_FILES = ("tokenizer*", "special_tokens_map.json", "added_tokens.json", "*.model", "*.jinja")


def image_placeholders(family: str, processor, views: int) -> str:
    """The image placeholders of one prompt, one per view, in the family's own framing."""
    if family in ("smolvlm", "idefics3", "paligemma"):
        return processor.image_token * views
    if family in ("qwen2_5_vl", "qwen3_vl"):     # the rope index finds images by their vision_start
        return f"<|vision_start|>{processor.image_token}<|vision_end|>" * views
    raise UserError(f"VLM backbone: model type {family!r} is not supported (supported: smolvlm, idefics3, "
                    "qwen2_5_vl, qwen3_vl, paligemma)")


# ---------------------------------------------------------------- where the weights come from

def resolve_weights(backbone: str, what: str = "VLM backbone", files: tuple[str, ...] = WEIGHT_FILES) -> dict:
    """`hf:REPO[@REV]` or a local folder -> the reference a run records: for the Hub the repo,
    the revision asked for and the commit it resolved to; for a folder its path and sha256.
    `what` names the weights in errors (model.vla_init resolves a pretrained policy the same way);
    `files` are the ones fetched and hashed (TOKENIZER_FILES: a tokenizer alone)."""
    if backbone.startswith("hf:"):
        repo, _, revision = backbone[3:].partition("@")
        folder = _snapshot(repo, revision or None, what, files)
        return {"backbone": backbone, "repo": repo, "revision": revision or "main", "commit": folder.name}
    folder = Path(backbone).expanduser().resolve()
    marker = _marker(files)
    if not (folder / marker).is_file():
        expected = "not conv, not hf:REPO[@REV]" if what == "VLM backbone" else "not hf:REPO[@REV]"
        raise UserError(f"{'model.backbone' if what == 'VLM backbone' else what} {backbone}: {expected}, and not "
                        f"a {'model' if marker == 'config.json' else 'tokenizer'} folder (no {folder / marker})")
    return {"backbone": backbone, "path": str(folder), "sha256": folder_sha256(folder, files)}


def _marker(files: tuple[str, ...]) -> str:
    return "config.json" if files == WEIGHT_FILES else "tokenizer_config.json"


def weights_folder(ref: dict, what: str = "VLM backbone", files: tuple[str, ...] = WEIGHT_FILES) -> Path:
    """The folder of a recorded reference, pinned: the Hub commit, or the folder whose sha256 still matches."""
    if "repo" in ref:
        return _snapshot(ref["repo"], ref["commit"], what, files)
    folder = Path(ref["path"])
    if not (folder / _marker(files)).is_file():
        raise UserError(f"{what} {folder}: the weights this run used are gone (no {_marker(files)})")
    if (now := folder_sha256(folder, files)) != ref["sha256"]:
        raise UserError(f"{what} {folder}: its files changed since the run was made (sha256 {now[:12]}, "
                        f"recorded {ref['sha256'][:12]}); restore them, or train a new run")
    return folder


def folder_sha256(folder: Path, patterns: tuple[str, ...] = WEIGHT_FILES) -> str:
    """One sha256 over the names and contents of a model folder's WEIGHT_FILES (or `patterns`)."""
    files = sorted({p for pattern in patterns for p in folder.rglob(pattern) if p.is_file()})
    h = hashlib.sha256()
    for p in files:
        h.update(f"{p.relative_to(folder).as_posix()} {sha256_file(p)}\n".encode())
    return h.hexdigest()


def _snapshot(repo: str, revision: str | None, what: str = "VLM backbone",
              files: tuple[str, ...] = WEIGHT_FILES) -> Path:
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError, OfflineModeIsEnabled
    at = f"@{revision}" if revision else ""
    line = f"hf download {repo}" + (f" --revision {revision}" if revision else "") + (
        "" if files == WEIGHT_FILES else " --include " + " ".join(f"'{f}'" for f in files))
    try:
        return Path(snapshot_download(repo, revision=revision, allow_patterns=list(files)))
    except (LocalEntryNotFoundError, OfflineModeIsEnabled):
        raise UserError(f"{what} hf:{repo}{at}: not in the Hugging Face cache and the Hub is not reachable "
                        f"(HF_HUB_OFFLINE or no network); download it first: {line}") from None
    except (HfHubHTTPError, OSError) as e:
        raise UserError(f"{what} hf:{repo}{at}: cannot fetch it ({str(e).splitlines()[0][:200]}); "
                        f"check the name, or download it first: {line}") from None


@contextmanager
def quiet_transformers():
    """transformers prints a loading report (e.g. the unused lm_head) and progress bars; a run shows neither."""
    from transformers.utils import logging as hf_logging
    level, bars = hf_logging.get_verbosity(), hf_logging.is_progress_bar_enabled()
    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()
    try:
        yield
    finally:
        hf_logging.set_verbosity(level)
        if bars:
            hf_logging.enable_progress_bar()


# ---------------------------------------------------------------- the backbone

class VlmBackbone(nn.Module):
    """A Hugging Face VLM's hidden states, projected to d_model, plus a proprio token -> H."""

    wants_text = True      # WorldPilotPolicy feeds it batch["instruction_text"]

    def __init__(self, cfg):
        super().__init__()
        from transformers import AutoModel, AutoProcessor
        spec = cfg.spec
        ref = cfg.backbone_weights or resolve_weights(spec.backbone)
        folder = weights_folder(ref)
        self.mode = spec.vlm_train
        with quiet_transformers():
            self.processor = AutoProcessor.from_pretrained(folder)
            # the base model, not ...ForConditionalGeneration: no lm_head over the vocabulary
            vlm, info = AutoModel.from_pretrained(folder, dtype=DTYPES[spec.vlm_dtype], output_loading_info=True)
        if info["missing_keys"]:   # randomly initialised weights would differ at every load
            raise UserError(f"VLM backbone {spec.backbone}: the weights lack {sorted(info['missing_keys'])[:3]}; "
                            "not a complete checkpoint of this model")
        self.family = vlm.config.model_type
        image_placeholders(self.family, self.processor, 1)          # an unsupported family fails here
        text = vlm.config.get_text_config()
        n = text.num_hidden_layers + 1                          # hidden_states: embeddings + each layer
        if not -n <= spec.vlm_layer < n:
            raise UserError(f"model.vlm_layer {spec.vlm_layer}: {spec.backbone} has {n - 1} layers, "
                            f"expected {-n}..{n - 1}")
        if self.mode == "lora":
            from peft import LoraConfig, get_peft_model
            vlm = get_peft_model(vlm, LoraConfig(r=spec.vlm_lora_rank, lora_alpha=spec.vlm_lora_rank,
                                                 target_modules=LORA_TARGETS, lora_dropout=0.0))
        elif self.mode == "frozen":
            vlm.requires_grad_(False)
        if spec.vlm_gradient_checkpointing and self.mode != "frozen":
            vlm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        self.vlm, self.layer = vlm, spec.vlm_layer
        self.project = nn.Linear(text.hidden_size, spec.d_model)
        self.proprio = nn.Linear(cfg.state_dim, spec.d_model)
        self.norm = nn.LayerNorm(spec.d_model)
        # checkpoints hold only what training changes; the rest is the recorded reference
        self.register_state_dict_post_hook(_drop_reference_weights)
        self.register_load_state_dict_post_hook(_reference_weights_not_missing)
        self.train()

    def kept(self, name: str) -> bool:
        """Whether the VLM weight `name` (under vlm.) is trained, so saved in a checkpoint."""
        return self.mode == "full" or (self.mode == "lora" and "lora_" in name)

    def train(self, mode: bool = True) -> VlmBackbone:
        super().train(mode)
        if self.mode == "frozen":
            self.vlm.eval()        # a frozen VLM never runs dropout
        return self

    def forward(self, images: torch.Tensor, instruction: list[str], state: torch.Tensor) -> torch.Tensor:
        B, V = images.shape[:2]
        if isinstance(instruction, torch.Tensor) or len(instruction) != B:
            raise UserError("VLM backbone: needs the instruction text, one string per sample "
                            "(batch['instruction_text'])")
        # the processor resizes and tokenises on the CPU, in numpy, as at inference
        pics = images.cpu().numpy()
        nested = [[pics[b, v] for v in range(V)] for b in range(B)]
        prompt = image_placeholders(self.family, self.processor, V)
        kwargs = {"do_image_splitting": False} if self.family in ("smolvlm", "idefics3") else {}   # one tile a view, as SmolVLA
        # padded on the right: a shorter prompt's positions and states are those it has alone
        inputs = self.processor(images=[p for s in nested for p in s] if self.family.startswith("qwen") else nested,
                                text=[prompt + t for t in instruction], return_tensors="pt", padding=True,
                                padding_side="right", **kwargs)
        inputs.pop("labels", None)
        device, dtype = self.project.weight.device, next(self.vlm.parameters()).dtype
        inputs = {k: v.to(device, dtype if v.is_floating_point() else v.dtype) for k, v in inputs.items()}
        with torch.set_grad_enabled(torch.is_grad_enabled() and self.mode != "frozen"):
            hidden = self.vlm(**inputs, output_hidden_states=True).hidden_states[self.layer]
        H = self.project(hidden.float())
        H = self.norm(torch.cat([H, self.proprio(state)[:, None]], dim=1))
        # the padded positions of shorter prompts, which the head's cross-attention leaves out
        pad = torch.cat([inputs["attention_mask"] == 0, torch.zeros(B, 1, dtype=torch.bool, device=device)], dim=1)
        return H, pad


def _drop_reference_weights(module: VlmBackbone, state: dict, prefix: str, _meta) -> None:
    for k in [k for k in state if k.startswith(prefix + "vlm.") and not module.kept(k)]:
        del state[k]


def _reference_weights_not_missing(module: VlmBackbone, keys) -> None:
    # keys are the whole model's: the VLM's untrained weights are missing on purpose
    keys.missing_keys[:] = [k for k in keys.missing_keys if ".vlm." not in f".{k}" or module.kept(k)]


def parameter_counts(model: nn.Module) -> dict[str, int]:
    """Parameters of a policy: total, trainable, and of its VLM (0 without one)."""
    vlm = getattr(getattr(model, "backbone", None), "vlm", None)
    return {"total": sum(p.numel() for p in model.parameters()),
            "trainable": sum(p.numel() for p in model.parameters() if p.requires_grad),
            "vlm": sum(p.numel() for p in vlm.parameters()) if vlm is not None else 0}
