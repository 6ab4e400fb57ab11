//! The network's sizes, as the reference constructors take them. Deserialises the model
//! fields of a VGGT `config.json` (the parity fixture's layout) and has the VGGT-1B preset.

use serde::{Deserialize, Serialize};

/// DINOv2 patch embed (`aggregator.patch_embed`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DinoConfig {
    /// Transformer blocks.
    pub depth: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// MLP hidden size / embed dim.
    pub mlp_ratio: f64,
    /// Register tokens.
    pub num_register_tokens: usize,
    /// Pos-embed interpolation uses antialiasing (VGGT: true).
    #[serde(default = "yes")]
    pub interpolate_antialias: bool,
    /// Pos-embed interpolation offset (VGGT: 0).
    #[serde(default)]
    pub interpolate_offset: f64,
    /// Biases on qkv / proj / MLP.
    #[serde(default = "yes")]
    pub qkv_bias: bool,
    /// Bias on the attention projection.
    #[serde(default = "yes")]
    pub proj_bias: bool,
    /// Biases on the MLP.
    #[serde(default = "yes")]
    pub ffn_bias: bool,
    /// "mlp" (only this is supported).
    #[serde(default = "mlp")]
    pub ffn_layer: String,
    /// Input channels of the patch conv.
    #[serde(default = "three")]
    pub in_chans: usize,
}

/// Alternating-attention aggregator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AggregatorConfig {
    /// Frame blocks (= global blocks).
    pub depth: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// MLP ratio.
    pub mlp_ratio: f64,
    /// Register tokens per frame.
    pub num_register_tokens: usize,
    /// Biases on qkv.
    #[serde(default = "yes")]
    pub qkv_bias: bool,
    /// Bias on the attention projection.
    #[serde(default = "yes")]
    pub proj_bias: bool,
    /// Biases on the MLP.
    #[serde(default = "yes")]
    pub ffn_bias: bool,
    /// Order of attention kinds per group (VGGT: frame, global).
    #[serde(default = "aa_order")]
    pub aa_order: Vec<String>,
    /// Blocks of each kind per group (VGGT: 1).
    #[serde(default = "one")]
    pub aa_block_size: usize,
    /// LayerNorm on q and k per head.
    #[serde(default = "yes")]
    pub qk_norm: bool,
    /// RoPE base frequency (<= 0 disables RoPE).
    #[serde(default = "rope_freq")]
    pub rope_freq: f64,
    /// Frames a learned per-frame time embedding covers (key `aggregator.frame_time_embed`,
    /// [1, T, 1, C], added to every token of frame i before the first block); 0: none,
    /// VGGT's layout. evrecon's own addition: VGGT reads an unordered set of views, so
    /// nothing but content tells frames 1..S-1 apart, and a small model on event frames, which
    /// look alike from one 50 ms window to the next, gave them all one pose. An event stream is
    /// ordered, so the time of each window is known and is given. Sequences longer than T
    /// frames are refused.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub frame_time_embed: usize,
}

/// The most frames [`AggregatorConfig::frame_time_embed`] may cover (a sequence of 1,024
/// event windows is 51 s at 50 ms; reconstruction chunks are 8-24).
pub const MAX_FRAME_TIMES: usize = 1024;

/// Camera head.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraHeadConfig {
    /// Trunk blocks.
    pub trunk_depth: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// MLP ratio.
    pub mlp_ratio: f64,
    /// Pose encoding ("absT_quaR_FoV" only).
    #[serde(default = "pose_encoding")]
    pub pose_encoding_type: String,
    /// Translation activation ("linear").
    #[serde(default = "linear")]
    pub trans_act: String,
    /// Quaternion activation ("linear").
    #[serde(default = "linear")]
    pub quat_act: String,
    /// Field-of-view activation ("relu").
    #[serde(default = "relu")]
    pub fl_act: String,
    /// Heads of an attention pooling over each frame's patch tokens, added to its camera token
    /// before the trunk (0: none, VGGT's layout). evrecon's own addition: a small model's
    /// camera tokens came out nearly the same for every frame after the first (0.6 % of their
    /// RMS apart, against 12 % for the patch tokens), so its camera head could not tell the
    /// frames' motions apart; pooling the patch tokens gives the head what differs between
    /// them, as pi3 decodes poses from patch tokens. Keys `camera_head.patch_pool.*`.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub patch_pool_heads: usize,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// A DPT dense head (depth or points).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DptConfig {
    /// Output channels including the confidence.
    pub output_dim: usize,
    /// "exp" (depth) or "inv_log" (points).
    pub activation: String,
    /// "expp1".
    pub conf_activation: String,
    /// Fusion width.
    pub features: usize,
    /// Channels of the four projections.
    pub out_channels: [usize; 4],
    /// Aggregator layers read.
    pub intermediate_layer_idx: [usize; 4],
    /// Adds the sin/cos position embedding.
    #[serde(default = "yes")]
    pub pos_embed: bool,
    /// Down-sampling of the output (1 for depth/points).
    #[serde(default = "one")]
    pub down_ratio: usize,
}

/// Everything that sizes a VGGT / EventVGGT network.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VggtConfig {
    /// Nominal image size of the pos-embed grid.
    pub img_size: usize,
    /// Patch size.
    pub patch_size: usize,
    /// Token width.
    pub embed_dim: usize,
    /// DINOv2 patch embed.
    pub dino: DinoConfig,
    /// Aggregator.
    pub aggregator: AggregatorConfig,
    /// Camera head.
    pub camera_head: CameraHeadConfig,
    /// Camera refinement iterations.
    #[serde(default = "four")]
    pub camera_num_iterations: usize,
    /// Point head.
    pub point_head: DptConfig,
    /// Depth head.
    pub depth_head: DptConfig,
    /// Frames per DPT chunk (memory only; values do not change).
    #[serde(default = "eight")]
    pub dpt_frames_chunk_size: usize,
}

fn yes() -> bool {
    true
}
fn one() -> usize {
    1
}
fn three() -> usize {
    3
}
fn four() -> usize {
    4
}
fn eight() -> usize {
    8
}
fn mlp() -> String {
    "mlp".into()
}
fn linear() -> String {
    "linear".into()
}
fn relu() -> String {
    "relu".into()
}
fn pose_encoding() -> String {
    "absT_quaR_FoV".into()
}
fn aa_order() -> Vec<String> {
    vec!["frame".into(), "global".into()]
}
fn rope_freq() -> f64 {
    100.0
}

impl VggtConfig {
    /// The official VGGT-1B (`facebook/VGGT-1B`): DINOv2 ViT-L/14 with registers, 24 + 24
    /// alternating blocks, 4-block camera trunk, DPT heads of width 256.
    pub fn vggt_1b() -> Self {
        let dpt = |output_dim, activation: &str| DptConfig {
            output_dim,
            activation: activation.into(),
            conf_activation: "expp1".into(),
            features: 256,
            out_channels: [256, 512, 1024, 1024],
            intermediate_layer_idx: [4, 11, 17, 23],
            pos_embed: true,
            down_ratio: 1,
        };
        VggtConfig {
            img_size: 518,
            patch_size: 14,
            embed_dim: 1024,
            dino: DinoConfig {
                depth: 24,
                num_heads: 16,
                mlp_ratio: 4.0,
                num_register_tokens: 4,
                interpolate_antialias: true,
                interpolate_offset: 0.0,
                qkv_bias: true,
                proj_bias: true,
                ffn_bias: true,
                ffn_layer: "mlp".into(),
                in_chans: 3,
            },
            aggregator: AggregatorConfig {
                depth: 24,
                num_heads: 16,
                mlp_ratio: 4.0,
                num_register_tokens: 4,
                qkv_bias: true,
                proj_bias: true,
                ffn_bias: true,
                aa_order: aa_order(),
                aa_block_size: 1,
                qk_norm: true,
                rope_freq: 100.0,
                frame_time_embed: 0,
            },
            camera_head: CameraHeadConfig {
                trunk_depth: 4,
                num_heads: 16,
                mlp_ratio: 4.0,
                pose_encoding_type: pose_encoding(),
                trans_act: linear(),
                quat_act: linear(),
                fl_act: relu(),
                patch_pool_heads: 0,
            },
            camera_num_iterations: 4,
            point_head: dpt(4, "inv_log"),
            depth_head: dpt(2, "exp"),
            dpt_frames_chunk_size: 8,
        }
    }

    /// The small VGGT-architecture network `evrecon train-teacher` trains from scratch on a
    /// CPU (no VGGT-1B weights can be had here): 96-wide tokens, 2 DINO blocks, 4 + 4
    /// aggregator blocks, 1 camera trunk block with 2 refinements, 32-wide DPT heads, 112 px
    /// input width. About 2.6 M parameters.
    pub fn small() -> Self {
        let mut c = Self::vggt_1b();
        c.img_size = 112;
        c.embed_dim = 96;
        c.dino.depth = 2;
        c.dino.num_heads = 4;
        c.dino.num_register_tokens = 2;
        c.aggregator.depth = 4;
        c.aggregator.num_heads = 4;
        c.aggregator.num_register_tokens = 2;
        c.camera_head.trunk_depth = 1;
        c.camera_head.num_heads = 4;
        c.camera_num_iterations = 2;
        for head in [&mut c.depth_head, &mut c.point_head] {
            head.features = 32;
            head.out_channels = [24, 48, 96, 96];
            head.intermediate_layer_idx = [0, 1, 2, 3];
        }
        c
    }

    /// A network small enough for finite-difference gradient checks and quick end-to-end
    /// tests: 16-wide tokens, 1 DINO block, 2 + 2 aggregator blocks, 8-wide DPT heads,
    /// 28 px input width (2 x 2 or 2 x 3 patches).
    pub fn tiny() -> Self {
        let mut c = Self::small();
        c.img_size = 28;
        c.embed_dim = 16;
        c.dino.depth = 1;
        c.dino.num_heads = 2;
        c.dino.num_register_tokens = 1;
        c.aggregator.depth = 2;
        c.aggregator.num_heads = 2;
        c.aggregator.num_register_tokens = 1;
        c.camera_head.num_heads = 2;
        for head in [&mut c.depth_head, &mut c.point_head] {
            head.features = 8;
            head.out_channels = [4, 8, 8, 8];
            head.intermediate_layer_idx = [0, 1, 1, 1];
        }
        c
    }

    /// A named preset (`vggt-1b`, `evrecon-small`, `evrecon-tiny`).
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "vggt-1b" | "vggt_1b" | "VGGT-1B" => Some(Self::vggt_1b()),
            "evrecon-small" | "small" => Some(Self::small()),
            "evrecon-tiny" | "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// The network input size for a `sensor_w x sensor_h` sensor: `img_size` wide, the height
    /// by aspect rounded to the patch size, at most square (what `reconstruct` and training
    /// both use, so a model sees at inference the size it trained on).
    pub fn input_size(&self, sensor_w: u32, sensor_h: u32) -> (u32, u32) {
        let p = self.patch_size as u32;
        let w = self.img_size as u32;
        let h = ((w as f64 * sensor_h as f64 / sensor_w as f64 / p as f64).round() as u32).max(1) * p;
        (w, h.min(w))
    }

    /// Index of the first patch token in each frame (camera + registers).
    pub fn patch_start_idx(&self) -> usize {
        1 + self.aggregator.num_register_tokens
    }

    /// Checks what the architecture requires of the sizes; the error says which.
    pub fn validate(&self) -> Result<(), String> {
        let c = self.embed_dim;
        if !c.is_multiple_of(self.dino.num_heads) || !c.is_multiple_of(self.aggregator.num_heads) {
            return Err(format!("embed_dim {c} is not divisible by the number of heads"));
        }
        if self.aggregator.rope_freq > 0.0 && !(c / self.aggregator.num_heads).is_multiple_of(4) {
            return Err("RoPE needs a head dimension divisible by 4".into());
        }
        if !(2 * c).is_multiple_of(self.camera_head.num_heads) {
            return Err("2 x embed_dim must be divisible by the camera head's heads".into());
        }
        if self.camera_head.patch_pool_heads > 0 && !(2 * c).is_multiple_of(self.camera_head.patch_pool_heads) {
            return Err("2 x embed_dim must be divisible by camera_head.patch_pool_heads".into());
        }
        if self.aggregator.frame_time_embed > MAX_FRAME_TIMES {
            return Err(format!("aggregator.frame_time_embed {}: at most {MAX_FRAME_TIMES} frames", self.aggregator.frame_time_embed));
        }
        if self.aggregator.aa_order != ["frame", "global"] || self.aggregator.aa_block_size != 1 {
            return Err("only aa_order [frame, global] with aa_block_size 1 is supported (VGGT's)".into());
        }
        if self.dino.ffn_layer != "mlp" {
            return Err(format!("ffn_layer {:?} is not supported (only \"mlp\")", self.dino.ffn_layer));
        }
        if self.camera_head.pose_encoding_type != "absT_quaR_FoV" {
            return Err("only the absT_quaR_FoV pose encoding is supported".into());
        }
        for head in [&self.depth_head, &self.point_head] {
            if head.intermediate_layer_idx.iter().any(|&i| i >= self.aggregator.depth) {
                return Err(format!("DPT layer indices {:?} exceed the aggregator depth {}", head.intermediate_layer_idx, self.aggregator.depth));
            }
            if head.pos_embed && (head.features % 8 != 0 || head.out_channels.iter().any(|c| c % 4 != 0)) {
                return Err("DPT pos-embed needs features % 8 == 0 and out_channels % 4 == 0".into());
            }
        }
        Ok(())
    }
}
