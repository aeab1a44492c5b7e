"""Training shards: every frame a trainer needs, decoded once, as memory-mappable .npy rows.

- `build`: `build_shards(dataset, out, cache=...)`, the `wp-data shards build` stage.
- `manifest`: the shard set's manifest.json (provenance, shapes, sha256), `verify_shards`.
- `dataset`: `ShardDataset`, the torch Dataset over the shards (no decoding).
- `normalization`, `instructions`: what the shards and the runtime both apply.
"""
from wp_data.shards.build import action_chunks, build_shards, resize_square_bilinear
from wp_data.shards.dataset import ShardDataset
from wp_data.shards.instructions import INSTRUCTION_DIM, embed_instruction
from wp_data.shards.manifest import FORMAT, ShardManifest, load_manifest, verify_shards
from wp_data.shards.normalization import Normalization

__all__ = ["FORMAT", "INSTRUCTION_DIM", "Normalization", "ShardDataset", "ShardManifest", "action_chunks",
           "build_shards", "embed_instruction", "load_manifest", "resize_square_bilinear", "verify_shards"]
