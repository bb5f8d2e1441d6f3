//! The default router model: a small image-patch / text-window dual encoder (candle).
//!
//! It plays the roles CLIPSeg and OWLv2 play in the paper with weights the project trains
//! itself (no pretrained checkpoint can be downloaded here): the image side gives an
//! L2-normalised feature per grid cell, the text side an L2-normalised embedding per token
//! window, and a cell's relevance to a window is σ(s · cos + b), trained SigLIP-style on
//! simulator renders with instance ids and landmark phrases (`memory::router_train`).

use crate::kernels::silu;
use candle_core::{D, DType, Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, Embedding, Linear, VarBuilder, conv2d, embedding, linear};
use serde::{Deserialize, Serialize};

/// The dual encoder's sizes, saved in `router.json`; `validate` checks they fit together.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Square input side in pixels.
    pub image_size: usize,
    /// Side of the pixel patches embedded first.
    pub patch: usize,
    /// Side of the output grid (cells = grid²).
    pub grid: usize,
    /// Width of the image encoder's hidden layers.
    pub hidden: usize,
    /// Feature dimension shared by cells and text windows.
    pub dim: usize,
    /// Words in the vocabulary, padding included.
    pub vocab_size: usize,
    /// Tokens per text window, and the stride between windows.
    pub window: usize,
    /// Tokens between the starts of consecutive windows (0 < stride ≤ window).
    pub stride: usize,
}

impl Config {
    /// The shipped sizes (128 px input, 8×8 grid, 64-dim features) for a vocabulary of `vocab_size`.
    pub fn default_for_vocab(vocab_size: usize) -> Self {
        Config { image_size: 128, patch: 8, grid: 8, hidden: 64, dim: 64, vocab_size, window: 12, stride: 6 }
    }

    /// Grid cells per image: grid².
    pub fn cells(&self) -> usize {
        self.grid * self.grid
    }

    /// Checks the sizes fit together, so a bad config fails here and not inside a forward.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let patches = self.image_size / self.patch.max(1);
        if self.patch == 0 || !self.image_size.is_multiple_of(self.patch) {
            return Err(format!("image_size {} is not a multiple of patch {}", self.image_size, self.patch));
        }
        if self.grid == 0 || patches != 2 * self.grid {
            return Err(format!("{patches} patches a side must be twice grid {}", self.grid));
        }
        if self.window == 0 || self.stride == 0 || self.stride > self.window {
            return Err(format!("window {} / stride {} must satisfy 0 < stride <= window", self.window, self.stride));
        }
        if self.vocab_size < 2 || self.dim == 0 || self.hidden == 0 {
            return Err("vocab_size, dim and hidden must be positive".into());
        }
        Ok(())
    }
}

fn l2_normalize(x: &Tensor) -> Result<Tensor> {
    let n = x.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?.clamp(1e-6, f64::MAX)?;
    x.broadcast_div(&n)
}

/// Image side: patches → linear → SiLU → 2×2 stride-2 conv → SiLU → 3×3 conv → SiLU → linear.
pub struct ImageEncoder {
    patch_embed: Linear,
    down: Conv2d,
    mix: Conv2d,
    out: Linear,
    patch: usize,
    hidden: usize,
}

impl ImageEncoder {
    /// The image side's layers, named under `vb`.
    pub fn new(vb: VarBuilder, cfg: &Config) -> Result<Self> {
        let down_cfg = Conv2dConfig { stride: 2, ..Default::default() };
        let mix_cfg = Conv2dConfig { padding: 1, ..Default::default() };
        Ok(ImageEncoder {
            patch_embed: linear(3 * cfg.patch * cfg.patch, cfg.hidden, vb.pp("patch_embed"))?,
            down: conv2d(cfg.hidden, cfg.hidden, 2, down_cfg, vb.pp("down"))?,
            mix: conv2d(cfg.hidden, cfg.hidden, 3, mix_cfg, vb.pp("mix"))?,
            out: linear(cfg.hidden, cfg.dim, vb.pp("out"))?,
            patch: cfg.patch,
            hidden: cfg.hidden,
        })
    }

    /// `images`: (b, 3, H, W) in [-0.5, 0.5] → (b, cells, dim), unit norm per cell.
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = images.dims4()?;
        let (ph, pw) = (h / self.patch, w / self.patch);
        let p = self.patch;
        let patches =
            images.reshape((b, c, ph, p, pw, p))?.permute((0, 2, 4, 1, 3, 5))?.reshape((b, ph * pw, c * p * p))?; // (b, patches, 3·p²)
        let x = silu(&self.patch_embed.forward(&patches)?)?; // (b, patches, hidden)
        let x = x.reshape((b, ph, pw, self.hidden))?.permute((0, 3, 1, 2))?.contiguous()?; // (b, hidden, ph, pw)
        let x = silu(&self.down.forward(&x)?)?; // (b, hidden, grid, grid)
        let x = (silu(&self.mix.forward(&x)?)? + &x)?;
        let (_, _, gh, gw) = x.dims4()?;
        let x = x.permute((0, 2, 3, 1))?.reshape((b, gh * gw, self.hidden))?; // (b, cells, hidden)
        l2_normalize(&self.out.forward(&x)?)
    }
}

/// Text side: token embeddings → masked mean over the window → linear → SiLU → linear.
pub struct TextEncoder {
    tokens: Embedding,
    fc1: Linear,
    fc2: Linear,
}

impl TextEncoder {
    /// The text side's layers, named under `vb`.
    pub fn new(vb: VarBuilder, cfg: &Config) -> Result<Self> {
        Ok(TextEncoder {
            tokens: embedding(cfg.vocab_size, cfg.dim, vb.pp("tokens"))?,
            fc1: linear(cfg.dim, cfg.dim, vb.pp("fc1"))?,
            fc2: linear(cfg.dim, cfg.dim, vb.pp("fc2"))?,
        })
    }

    /// `ids`: (n, window) u32, padded with 0; `mask`: (n, window) f32, 1 for real tokens →
    /// (n, dim), unit norm per window.
    pub fn forward(&self, ids: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let e = self.tokens.forward(ids)?; // (n, window, dim)
        let m = mask.unsqueeze(2)?; // (n, window, 1)
        let count = mask.sum_keepdim(1)?.clamp(1.0, f64::MAX)?; // (n, 1)
        let mean = e.broadcast_mul(&m)?.sum(1)?.broadcast_div(&count)?; // (n, dim)
        let x = silu(&self.fc1.forward(&mean)?)?;
        l2_normalize(&(self.fc2.forward(&x)? + mean)?)
    }
}

/// Both encoders and the learned logit scale and bias.
pub struct DualEncoder {
    /// Observation → one feature per grid cell.
    pub image: ImageEncoder,
    /// Token window → one embedding.
    pub text: TextEncoder,
    logit_scale: Tensor,
    logit_bias: Tensor,
    /// The sizes it was built with.
    pub cfg: Config,
}

impl DualEncoder {
    /// Both encoders and the logit scale and bias, named under `vb`; fresh tensors start at SigLIP's
    /// initialisation.
    pub fn new(vb: VarBuilder, cfg: &Config) -> Result<Self> {
        // SigLIP's initialisation: scale log(10), bias −10, so that the loss starts sane.
        let logit_scale = vb.get_with_hints(1, "logit_scale", candle_nn::Init::Const(10f64.ln()))?;
        let logit_bias = vb.get_with_hints(1, "logit_bias", candle_nn::Init::Const(-10.0))?;
        Ok(DualEncoder {
            image: ImageEncoder::new(vb.pp("image"), cfg)?,
            text: TextEncoder::new(vb.pp("text"), cfg)?,
            logit_scale,
            logit_bias,
            cfg: cfg.clone(),
        })
    }

    /// Pairwise logits: `cells` (n, dim) × `texts` (m, dim) → (n, m).
    pub fn logits(&self, cells: &Tensor, texts: &Tensor) -> Result<Tensor> {
        let cos = cells.matmul(&texts.t()?)?;
        cos.broadcast_mul(&self.logit_scale.exp()?)?.broadcast_add(&self.logit_bias)
    }

    /// The scale and bias as plain numbers, for the fast inference path.
    pub fn scale_and_bias(&self) -> Result<(f32, f32)> {
        let s = self.logit_scale.to_dtype(DType::F32)?.exp()?.to_vec1::<f32>()?[0];
        let b = self.logit_bias.to_dtype(DType::F32)?.to_vec1::<f32>()?[0];
        Ok((s, b))
    }
}
