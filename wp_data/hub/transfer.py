"""`wp-data hub push|pull`: datasets and prior caches to and from the Hugging Face Hub.

Both travel as Hub *dataset* repos with a generated card (README.md) that states their
provenance: for a LeRobot dataset its shape and fingerprint, for a prior cache the WAM
(name, weights hash, preprocessing) and the dataset it was computed from. `push --dry-run`
shows the files and the card without sending anything. `pull` downloads through
huggingface_hub's cache (so HF_HUB_OFFLINE=1 pulls from a populated local cache), checks
what arrived, then moves it into place atomically.
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from wp_data.core import outputs
from wp_data.core.errors import UserError

CARD = "README.md"


@dataclass
class PushPlan:
    repo_id: str
    kind: str                 # "dataset" | "cache"
    root: Path
    files: list[str]          # relative paths, the card not included
    card: str

    def summary(self) -> str:
        size = sum((self.root / f).stat().st_size for f in self.files)
        lines = [f"push {self.kind} {self.root} -> hf://datasets/{self.repo_id}: {len(self.files)} files "
                 f"({size / 1e6:.1f} MB) + {CARD}"]
        lines += [f"  {f}" for f in self.files]
        return "\n".join(lines)


def kind_of(path: Path) -> str:
    if (path / "manifest.json").exists():
        return "cache"
    if (path / "meta" / "info.json").exists():
        return "dataset"
    if (path / "shards").exists():
        raise UserError(f"{path}: an unfinished prior cache (no manifest.json); finish the precompute first")
    raise UserError(f"{path}: neither a LeRobot dataset (meta/info.json) nor a prior cache (manifest.json)")


def _files(root: Path) -> list[str]:
    """Relative paths to upload. Hidden files are work files (plans, temps); the card is
    generated; a symlink that leaves the root is refused (it would upload, e.g., /etc files)."""
    real = root.resolve()
    out = []
    for folder, dirs, names in os.walk(root):          # does not follow linked folders
        for name in [*dirs, *names]:
            p = Path(folder) / name
            rel = p.relative_to(root)
            if any(part.startswith(".") for part in rel.parts):
                continue
            if p.is_symlink():
                target = p.resolve()
                if target != real and real not in target.parents:
                    raise UserError(f"{p}: a symlink to {target}, outside {root}; copy the file in or remove the link")
                if target.is_dir():
                    raise UserError(f"{p}: a symlink to a folder; hub push uploads files only")
            if name in names and str(rel) != CARD and p.is_file():
                out.append(str(rel))
    return sorted(out)


def cache_card(root: Path, repo_id: str) -> str:
    from wp_data.cache.prior_cache import PriorCache

    m = PriorCache.open(root).manifest
    w, d = m["wam"], m["dataset"]
    return "\n".join([
        "---", "tags: [wp_data, world-pilot, wam-prior-cache, robotics]", "---", "",
        f"# {repo_id}: WAM prior cache", "",
        f"Scene-evolution latents, anticipated trajectories and values of a frozen world-action model, "
        f"one row per dataset frame, written by `wp-data precompute` (format {m['format_version']}).", "",
        "## Provenance", "",
        f"- WAM: `{w['name']}`, weights sha256 `{w['weights_sha256']}`",
        f"- WAM horizon {w['horizon']}, action dim {w['action_dim']}, views {w['views']}, latents {w['latent_shape']}",
        f"- WAM input preprocessing: `{json.dumps(w.get('preprocessing'))}`",
        f"- trajectory normalisation: `{json.dumps(w.get('trajectory_normalisation'))}`",
        f"- dataset: `{d.get('repo_id')}`, fingerprint `{d.get('fingerprint')}`, "
        f"{d.get('total_episodes')} episodes, {d.get('total_frames')} frames",
        f"- rows: {m['rows']} in {len(m['shards'])} shards of {m['shard_rows']}; "
        "every shard's sha256 is in `manifest.json`", "",
        "## Use", "", "```", f"wp-data hub pull {repo_id} --out priors/", "wp-data cache verify priors/ --dataset DATASET",
        "```", "`wp_data.cache.prior_cache.PriorCache.open(path)` gives memory-mapped `.latents`, `.trajectory`, "
        "`.value`; `wp-data cache export` writes the World Pilot per-episode .npz layout.", ""])


def dataset_card(root: Path, repo_id: str) -> str:
    from wp_data.cache.prior_cache import dataset_fingerprint, dataset_repo_id

    info = json.loads((root / "meta" / "info.json").read_text())
    feats = [f"- `{k}`: {v.get('dtype')} {v.get('shape')}" for k, v in info.get("features", {}).items()]
    lines = ["---", "tags: [wp_data, LeRobot, robotics]", "task_categories: [robotics]", "---", "",
             f"# {repo_id}", "",
             f"A LeRobot {info.get('codebase_version')} dataset written by wp_data: {info.get('total_episodes')} "
             f"episodes, {info.get('total_frames')} frames at {info.get('fps')} fps, robot {info.get('robot_type')}.",
             "", "## Provenance", "", f"- dataset: `{dataset_repo_id(root, info)}`",
             f"- fingerprint (wp_data.cache.prior_cache.dataset_fingerprint): "
             f"`{dataset_fingerprint(root)}`"]
    report = root / "ingest_report.json"
    if report.exists():
        try:
            sources = json.loads(report.read_text()).get("sources") or json.loads(report.read_text()).get("inputs")
        except json.JSONDecodeError:
            sources = None
        names = [Path(str(s)).name for s in sources] if isinstance(sources, list) else None
        lines.append("- ingested by `wp-data ingest`; report in `ingest_report.json`"
                     + (f"; sources: {', '.join(names)}" if names else ""))
    lines += ["", "## Features", "", *feats, "", "## Use", "", "```",
              f"wp-data hub pull {repo_id} --out data/", "```",
              "then `LeRobotDataset(repo_id, root='data/')` loads it.", ""]
    return "\n".join(lines)


def check_repo_id(repo_id: str) -> str:
    """OWNER/NAME as the Hub spells it, checked before it names a URL or a cache folder."""
    from huggingface_hub.utils import HFValidationError, validate_repo_id
    try:
        validate_repo_id(repo_id)
    except HFValidationError as e:
        raise UserError(f"repo id {repo_id!r}: {e}") from None
    if repo_id.count("/") != 1:
        raise UserError(f"repo id {repo_id!r}: expected OWNER/NAME")
    return repo_id


def plan_push(path: str | Path, repo_id: str) -> PushPlan:
    root = Path(path)
    check_repo_id(repo_id)
    kind = kind_of(root)
    card = cache_card(root, repo_id) if kind == "cache" else dataset_card(root, repo_id)
    return PushPlan(repo_id, kind, root, _files(root), card)


def push(path: str | Path, repo_id: str, dry_run: bool = False, private: bool = False) -> PushPlan:
    """Upload a dataset or cache with its card in one commit (or only plan it with dry_run)."""
    plan = plan_push(path, repo_id)
    if dry_run:
        return plan
    from huggingface_hub import CommitOperationAdd, HfApi
    from huggingface_hub.errors import HfHubHTTPError

    api = HfApi()
    ops = [CommitOperationAdd(path_in_repo=f, path_or_fileobj=str(plan.root / f)) for f in plan.files]
    ops.append(CommitOperationAdd(path_in_repo=CARD, path_or_fileobj=plan.card.encode()))
    try:
        api.create_repo(repo_id, repo_type="dataset", private=private, exist_ok=True)
        api.create_commit(repo_id, operations=ops, repo_type="dataset",
                          commit_message=f"wp_data: upload {plan.kind} ({len(plan.files)} files)")
    except (HfHubHTTPError, OSError) as e:
        raise UserError(f"push to {repo_id} failed: {str(e).splitlines()[0]}") from None
    return plan


def pull(repo_id: str, out: str | Path, revision: str | None = None, cache_dir: str | Path | None = None,
         overwrite: bool = False) -> Path:
    """Download a dataset or cache repo to `out` (checked, then renamed into place).

    `out` follows the output rule (`wp_data.core.outputs`): absent, empty or an earlier pull's."""
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError

    check_repo_id(repo_id)
    with outputs.claim_output(out, "hub pull", overwrite=overwrite) as out:
        try:
            snap = Path(snapshot_download(repo_id, repo_type="dataset", revision=revision, cache_dir=cache_dir))
        except LocalEntryNotFoundError:
            raise UserError(f"{repo_id}: not in the local Hugging Face cache and the Hub is unreachable "
                            f"(HF_HUB_OFFLINE={os.environ.get('HF_HUB_OFFLINE', '0')})") from None
        except (HfHubHTTPError, OSError, ValueError) as e:
            raise UserError(f"pull {repo_id} failed: {str(e).splitlines()[0]}") from None
        with outputs.staged_dir(out, "hub pull", repo_id=repo_id, revision=revision) as tmp:
            shutil.copytree(snap, tmp, symlinks=False)   # resolve the cache's blob links into real files
            if kind_of(tmp) == "cache":
                from wp_data.cache.worldpilot_npz import verify
                findings = verify(tmp)
                if findings:
                    raise UserError(f"{repo_id}: the pulled cache fails verify: {findings[0]}")
    return out
