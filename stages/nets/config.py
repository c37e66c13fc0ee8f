"""Model configuration: a frozen dataclass with named presets (a misspelled key is an error)."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields, replace

SCENE_ENCODERS = ("kpconv", "linear")
ATTN_BACKENDS = ("full", "linear", "mixed")  # stages.nets.attention.layer_backend says what each does
# fields left out of a model's JSON at their defaults (the full model, the first design), so that its JSON and
# the artifacts' recorded config are what they were before the field existed
OMITTED_AT_DEFAULT = ("scene_encoder", "align", "fine_level", "attn_shared", "fine_readout", "scene_features",
                      "point_layout")


@dataclass(frozen=True)
class ModelConfig:
    name: str = "paper"
    # image side
    backbone: str = "convformer_b36"
    image_width: int = 480  # queries are resized to this (aspect not kept, as in the paper)
    image_height: int = 480
    coarse_dim: int = 512   # C_c
    fine_dim: int = 128     # C_f
    # scene side
    num_gaussians: int = 100_000  # after the opacity filter, uniformly subsampled
    scene_features: str = "raw"   # each Gaussian's encoder input: raw (its SH, quaternion and scales as stored,
    #                               57) | invariant (DC colour, sorted scales, the normal's outer product, 14)
    min_opacity: float = 0.9
    kp_dims: tuple[int, int, int] = (128, 256, 512)
    kp_groups: int = 32
    num_points: int = 8192   # target N_g: the last stage's voxel size is chosen to give about this many points
    point_layout: str = "grid"  # where the encoder's points of each stage are: grid (a uniform voxel grid, the
    #                             paper's KPConv) | adaptive (octree leaves of about equal Gaussian counts, each
    #                             point with its own radius: points follow the Gaussians, not the space)
    conv_radius: float = 2.5  # KPConv radius in voxels of each stage
    max_neighbors: tuple[int, int, int] = (32, 32, 32)
    # alignment and matching
    attn_heads: int = 8
    attn_pairs: int = 4      # (self, cross) pairs
    attn_backend: str = "full"  # full (SDPA) | linear | mixed (linear self layers, SDPA cross layers)
    attn_shared: bool = True    # one set of attention weights for the image and the scene stream (the first
    #                             design) | False: each stream its own
    temperature: float = 0.1
    threshold: float = 0.3   # theta_c
    window: int = 5          # fine window w
    fine_heads: int = 4
    fine_readout: str = "mean"  # a fine match's position: mean (the heatmap's expectation over the window, LoFTR) |
    #                             peak (the expectation over the 3 x 3 fine pixels around its maximum); inference only
    # matcher design (issue 13). The defaults are the first design, so that checkpoints written before these
    # fields existed load as they were trained; both presets set the current design.
    anchor: str = "centroid"     # a scene point's 3D position: centroid (of its last-stage voxel) | gaussian
    #                              (the real Gaussian nearest to it: what the image shows, for GT and PnP)
    fine_query: str = "coarse"   # fine heatmap query: coarse (the aligned coarse token) | anchor (+ the
    #                              anchor Gaussian's own first-stage KPConv feature)
    window_origin: str = "corner"  # fine window placement: corner (starts at the cell's corner) | centre
    dustbin: bool = False        # a learned "no match" row and column in both softmaxes of the dual-softmax
    pe_bands: int = 0            # Fourier bands of the 3D positional encoding (0: an MLP of xyz, the first design)
    # ablations (paper Table 5); the defaults are the full model
    scene_encoder: str = "kpconv"  # kpconv | linear: one nn.Linear(57, C_c) on sampled Gaussians, no KPConv
    align: bool = True       # False: no positional encodings, no attention; dual-softmax on the encoder outputs
    fine_level: bool = True  # False: coarse only, no fine heads; a match's 2D point is its cell's centre

    def __post_init__(self):
        if self.scene_encoder not in SCENE_ENCODERS:
            raise ValueError(f"scene_encoder {self.scene_encoder!r}: expected one of {', '.join(SCENE_ENCODERS)}")
        if self.attn_backend not in ATTN_BACKENDS:
            raise ValueError(f"attn_backend {self.attn_backend!r}: expected one of {', '.join(ATTN_BACKENDS)}")
        for k, ok in (("anchor", ("centroid", "gaussian")), ("fine_query", ("coarse", "anchor")),
                      ("window_origin", ("corner", "centre")), ("fine_readout", ("mean", "peak")),
                      ("scene_features", ("raw", "invariant")), ("point_layout", ("grid", "adaptive"))):
            if getattr(self, k) not in ok:
                raise ValueError(f"{k} {getattr(self, k)!r}: expected one of {', '.join(ok)}")
        if self.fine_query == "anchor" and self.anchor != "gaussian":
            raise ValueError("fine_query 'anchor' needs anchor 'gaussian'")
        if self.image_width % 8 or self.image_height % 8:
            raise ValueError(f"image size {self.image_width}x{self.image_height} must be a multiple of 8")
        if self.coarse_dim % self.attn_heads or self.fine_dim % self.fine_heads:
            raise ValueError("feature dims must be divisible by the number of heads")

    def to_json(self) -> dict:
        """Every field, except those of OMITTED_AT_DEFAULT left at their default: a full model's JSON (and so
        the config recorded in its artifacts, which a rerun compares) is the same as before those fields
        existed. ``from_json`` fills the defaults back in."""
        d = asdict(self)
        for k in OMITTED_AT_DEFAULT:
            if d[k] == ModelConfig.__dataclass_fields__[k].default:
                del d[k]
        return d

    @classmethod
    def from_json(cls, data: dict) -> "ModelConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown model config keys: {', '.join(sorted(unknown))}")
        data = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**data)

    def dumps(self) -> str:
        return json.dumps(self.to_json(), sort_keys=True)

    def with_(self, **changes) -> "ModelConfig":
        return replace(self, **changes)


# the current matcher design: real-Gaussian anchors, anchor-aware fine queries, centred fine windows, a Fourier 3D
# positional encoding (EXPERIMENTS.md, H-D13; dustbins are off: H-DB)
DESIGN = dict(anchor="gaussian", fine_query="anchor", window_origin="centre", pe_bands=6)

PRESETS = {
    # the paper's numbers (section 4, implementation details)
    "paper": ModelConfig(**DESIGN),
    # sized for a 2-core CPU: convformer_s18 (0.09 s against 0.74 s for b36 at 480x480 here), half the widths, 80K
    # Gaussians, one linear-attention pair, 320 x 240 queries, a centred 8-wide fine window read near its peak and
    # theta_c = 0 (why each: docs/network.md; EXPERIMENTS.md, G80, H3, H-PK, H-TC)
    "cpu": ModelConfig(name="cpu", backbone="convformer_s18", image_width=320, image_height=240, coarse_dim=256, fine_dim=64, num_gaussians=80_000,
                       kp_dims=(64, 128, 256), kp_groups=16, num_points=2048, max_neighbors=(24, 24, 24),
                       attn_heads=8, attn_pairs=1, attn_backend="linear", fine_heads=4, window=8, threshold=0.0,
                       fine_readout="peak", **DESIGN),
}


def preset(name: str) -> ModelConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name]
