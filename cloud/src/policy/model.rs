//! The DreamFly policy network (paper §3.3 fusion + §3.4 backbone), candle-transformers style.
//!
//! Vision: a patch stem over the policy's own downsampled frame, concatenated per cell with
//! the frozen router's cell feature and relevance (the router is the frozen vision tower;
//! its grid and the patch grid coincide), projected to `hidden` → Z_t (b, P, d).
//! Memory: slot encoder φ (MLP) on r = [e_anc; e_pro; ρ; log(1+δ)], masked multi-head
//! cross-attention with Z_t as queries, and the gated residual
//! Z̃ = Z + M_img ⊙ (1 + tanh(Z W_G + b_G)) ⊙ (C W_O), with W_O, W_G, b_G zero-initialised
//! so the adapter starts as the identity. Backbone: a pre-LN transformer over
//! [Z̃; BOS words ASSIST executed actions; action slots], then full-vocabulary logits read at
//! the shifted positions q_h.
//!
//! The sequence is the reader's layout (tokens.rs): [BOS] words [ASSIST], then the latest
//! executed actions read causally, then the K slots; the text attends only to the text, and
//! each executed action and word carries learned marks of its place in its leg, its leg and
//! its clause. The context never attends to the action slots, so the prefix-cached pass
//! ([`DreamFlyPolicy::encode_prefix`], [`DreamFlyPolicy::forward_slots`]) is exact: the
//! context's keys and values in every layer are the same for all denoising steps of a
//! decision, computed once, and each step runs only the K slots through the layers.

use super::tokens::{MAX_LEG, MAX_PLACE, PolicyVocab};
use crate::kernels::{LayerNorm, layer_norm, masked_softmax, silu};
use crate::memory::EXECUTED_KEPT;
use crate::text::MAX_CLAUSE;
use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Embedding, Linear, VarBuilder, embedding};
use serde::{Deserialize, Serialize};

/// The policy network's sizes, saved in `policy.json`; `validate` checks they fit together.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Words in the shared vocabulary (V adds the action tokens and specials).
    pub word_vocab: usize,
    /// Longest instruction in tokens; longer ones are refused, not cut (the goal is at the end).
    pub max_text: usize,
    /// Width d of the token stream.
    pub hidden: usize,
    /// Attention heads per backbone layer; divides `hidden`.
    pub heads: usize,
    /// Transformer layers of the backbone.
    pub layers: usize,
    /// Hidden width of each layer's feed-forward block.
    pub ffn: usize,
    /// Side of the frame the patch stem sees, and its patch side.
    pub image_size: usize,
    /// Side of the patches the stem embeds; divides `image_size`.
    pub patch: usize,
    /// The router's cell feature size; each cell brings `router_dim + 1` numbers (+ relevance).
    pub router_dim: usize,
    /// Memory slots read: the memory's capacity.
    pub slots: usize,
    /// Heads of the memory adapter's cross-attention; divides `hidden`.
    pub memory_heads: usize,
    /// Action-chunk length K.
    pub k: usize,
    /// How many of the latest executed actions the policy reads after [ASSIST] (at most the
    /// `EXECUTED_KEPT` a memory keeps).
    pub history: usize,
    /// How the image tokens read the memory slots.
    pub memory: MemoryReading,
    /// How the instruction is read: the word vocabulary (older checkpoints) or the
    /// pretrained text encoder.
    #[serde(default, skip_serializing_if = "TextInput::is_vocabulary")]
    pub text: TextInput,
}

/// How the policy reads the instruction.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TextInput {
    /// Word ids of the vocabulary, embedded by the token table.
    #[default]
    Vocabulary,
    /// The frozen pretrained encoder's per-piece features, projected to `hidden` and added to
    /// the piece token's embedding (`text::encoder`).
    Encoder {
        /// The encoder's name (`text-encoder.json`).
        name: String,
        /// SHA-256 of the encoder's weights; loading checks it.
        sha256: String,
        /// Width of a piece's features.
        width: usize,
    },
}

impl TextInput {
    /// Whether it is the vocabulary path.
    pub fn is_vocabulary(&self) -> bool {
        *self == TextInput::Vocabulary
    }

    /// The width of the features a context must bring (0 on the vocabulary path).
    pub fn width(&self) -> usize {
        match self {
            TextInput::Vocabulary => 0,
            TextInput::Encoder { width, .. } => *width,
        }
    }
}

/// How the image tokens read the memory slots (the paper's "w/o memory" ablation is `None`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MemoryReading {
    /// The gated cross-attention adapter of §3.3, zero-initialised to the identity.
    GatedCrossAttention,
    /// No adapter: Z̃ = Z.
    None,
}

impl Config {
    /// The shipped sizes for a vocabulary of `word_vocab` words.
    pub fn default_for_vocab(word_vocab: usize) -> Self {
        Config {
            word_vocab,
            max_text: 384,
            hidden: 128,
            heads: 4,
            layers: 3,
            ffn: 256,
            image_size: 64,
            patch: 8,
            router_dim: 64,
            slots: 16,
            memory_heads: 4,
            k: 4,
            history: 64,
            memory: MemoryReading::GatedCrossAttention,
            text: TextInput::Vocabulary,
        }
    }

    /// The tiny sizes of tests and of the lab's tiny preset: seconds to train.
    pub fn tiny(word_vocab: usize) -> Self {
        Config { hidden: 32, heads: 2, layers: 1, ffn: 64, memory_heads: 2, ..Config::default_for_vocab(word_vocab) }
    }

    /// P, the image tokens: (image_size / patch)², one per router cell.
    pub fn image_tokens(&self) -> usize {
        let side = self.image_size / self.patch.max(1);
        side * side
    }

    /// Width of a memory row r = [e_anc; e_pro; ρ; log(1+δ)]: 2·router_dim + 2.
    pub fn slot_width(&self) -> usize {
        2 * self.router_dim + 2
    }

    /// The policy's vocabulary V over `word_vocab` words.
    pub fn vocab(&self) -> PolicyVocab {
        PolicyVocab::from_word_count(self.word_vocab)
    }

    /// The longest sequence: image tokens, [BOS], the words, [ASSIST], the history, the slots.
    pub fn max_len(&self) -> usize {
        self.image_tokens() + self.max_text + self.history + 2 + self.k
    }

    /// Whether this model can start from `other`'s weights (`lab train policy --init`): the
    /// same config up to the paper's ablations of it, so that they start from the same weights
    /// as the full model: another chunk length K (the slots' position rows are cut or added)
    /// and no memory adapter (`other`'s is not read). Adding an adapter is not one.
    pub fn can_start_from(&self, other: &Config) -> bool {
        let memory = if self.memory == MemoryReading::None { other.memory } else { self.memory };
        Config { k: other.k, memory, ..self.clone() } == *other
    }

    /// Checks the sizes fit together; the error says which do not.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.k == 0 {
            return Err("k (the action-chunk length) must be at least 1".into());
        }
        if self.patch == 0 || !self.image_size.is_multiple_of(self.patch) {
            return Err(format!("image_size {} is not a multiple of patch {}", self.image_size, self.patch));
        }
        if self.heads == 0 || !self.hidden.is_multiple_of(self.heads) {
            return Err(format!("hidden {} is not divisible by heads {}", self.hidden, self.heads));
        }
        if self.memory_heads == 0 || !self.hidden.is_multiple_of(self.memory_heads) {
            return Err(format!("hidden {} is not divisible by memory_heads {}", self.hidden, self.memory_heads));
        }
        if self.layers == 0 || self.ffn == 0 || self.max_text == 0 || self.slots == 0 || self.router_dim == 0 {
            return Err("layers, ffn, max_text, slots and router_dim must be positive".into());
        }
        if self.history == 0 {
            return Err("history must be at least 1: slot 0 is read at the last executed action".into());
        }
        if self.history > EXECUTED_KEPT {
            return Err(format!("history {} is longer than the {EXECUTED_KEPT} actions a memory keeps", self.history));
        }
        if self.word_vocab < 2 {
            return Err("word_vocab must hold at least [PAD] and [UNK]".into());
        }
        if let TextInput::Encoder { width: 0, .. } = self.text {
            return Err("the text encoder's width must be positive".into());
        }
        Ok(())
    }
}

/// One batch of decisions, as tensors.
pub struct Inputs {
    /// (b, 3, S, S) in [−0.5, 0.5].
    pub pixels: Tensor,
    /// (b, P, router_dim + 1): the router's cell features and relevance.
    pub cells: Tensor,
    /// (b, slots, 2·router_dim + 2) and (b, slots) validity μ.
    pub slots: Tensor,
    /// (b, slots) validity μ.
    pub slot_valid: Tensor,
}

/// The sequence part after the image tokens, padded: ids (b, L), key mask (b, P + L),
/// the flat indices b·T + q_h of the K query positions (b·K), and each sample's decision
/// step (b) with a one-hot of its [ASSIST] position (b, L, 1). `structure` is the additive
/// bias (b, 1, T, T) of who may attend to whom beyond the key mask (features.rs), if any.
pub struct Tokens {
    /// Token ids (b, L).
    pub ids: Tensor,
    /// 1 for a real position, 0 for batch padding (b, P + L).
    pub key_mask: Tensor,
    /// The flat indices b·T + q_h of the positions that predict the K slots (b·K).
    pub queries: Tensor,
    /// Who may attend to whom beyond the key mask, additive (b, 1, T, T).
    pub structure: Tensor,
    /// Position ids (b, P + L).
    pub positions: Tensor,
    /// The token part's marks.
    pub marks: Marks,
    /// The text encoder's features at each piece's place, 0 elsewhere (b, L, width); `None`
    /// on the vocabulary path.
    pub text: Option<Tensor>,
}

/// Each token's place in its leg and its leg's index, 0 where it is no executed action, and
/// its clause, 0 where it is no word (each (b, L)).
pub struct Marks {
    /// Place of an executed action in its leg, from 1; 0 elsewhere.
    pub place: Tensor,
    /// Index of an executed action's leg in the route, from 1; 0 elsewhere.
    pub leg: Tensor,
    /// Clause of a word, from 1; 0 elsewhere.
    pub clause: Tensor,
}

/// The context part alone, for the prefix cache: ids (b, Lc) of [BOS] words [ASSIST], key
/// mask (b, P + Lc), decision steps (b), the [ASSIST] one-hot (b, Lc, 1), the flat index
/// b·Tc + q_0 (b) of the position that predicts slot 0, and each sample's slot positions (b, K).
pub struct ContextTokens {
    /// Token ids (b, Lc).
    pub ids: Tensor,
    /// 1 for a real position, 0 for batch padding (b, P + Lc).
    pub key_mask: Tensor,
    /// The flat index b·Tc + q_0 of the position that predicts slot 0 (b).
    pub assist_index: Tensor,
    /// The context's own attention structure (b, 1, Tc, Tc).
    pub structure: Tensor,
    /// The K slots' position ids (b, K).
    pub slot_positions: Tensor,
    /// Position ids (b, P + Lc).
    pub positions: Tensor,
    /// The context's marks (b, Lc).
    pub marks: Marks,
    /// The text encoder's features at each piece's place (b, Lc, width), as in [`Tokens`].
    pub text: Option<Tensor>,
}

/// What a decision keeps from its context pass: per layer the context's keys and values
/// (b, heads, Tc, hd), the context key bias (b, 1, 1, Tc), [ASSIST]'s last hidden state (b, 1, d)
/// (it predicts slot 0) and the slots' positions (b, K).
pub struct PrefixCache {
    keys: Vec<Tensor>,
    values: Vec<Tensor>,
    bias: Tensor,
    assist: Tensor,
    slot_positions: Tensor,
}

impl PrefixCache {
    /// One batch cache from caches of any context lengths: shorter ones are padded with
    /// masked keys, so each row can be encoded at its own length (no padding compute).
    pub fn stack(caches: &[PrefixCache]) -> Result<PrefixCache> {
        let longest = caches.iter().map(|c| c.bias.dim(3)).collect::<Result<Vec<_>>>()?.into_iter().max().unwrap_or(0);
        let pad = |t: &Tensor, dim: usize, value: f64| -> Result<Tensor> {
            let missing = longest - t.dim(dim)?;
            if missing == 0 {
                return Ok(t.clone());
            }
            let mut shape = t.dims().to_vec();
            shape[dim] = missing;
            let fill = (Tensor::ones(shape, t.dtype(), t.device())? * value)?;
            Tensor::cat(&[t, &fill], dim)
        };
        let layers = caches.first().map_or(0, |c| c.keys.len());
        let per_layer = |pick: fn(&PrefixCache) -> &Vec<Tensor>, l: usize| -> Result<Tensor> {
            Tensor::cat(&caches.iter().map(|c| pad(&pick(c)[l], 2, 0.0)).collect::<Result<Vec<_>>>()?, 0)
        };
        let cat = |pick: fn(&PrefixCache) -> &Tensor| Tensor::cat(&caches.iter().map(pick).collect::<Vec<_>>(), 0);
        Ok(PrefixCache {
            keys: (0..layers).map(|l| per_layer(|c| &c.keys, l)).collect::<Result<_>>()?,
            values: (0..layers).map(|l| per_layer(|c| &c.values, l)).collect::<Result<_>>()?,
            bias: Tensor::cat(&caches.iter().map(|c| pad(&c.bias, 3, -1e9)).collect::<Result<Vec<_>>>()?, 0)?,
            assist: cat(|c| &c.assist)?,
            slot_positions: cat(|c| &c.slot_positions)?,
        })
    }

    /// The cache of the batch rows `idx` (u32), in that order.
    pub fn select(&self, idx: &Tensor) -> Result<PrefixCache> {
        let pick = |ts: &[Tensor]| ts.iter().map(|t| t.index_select(idx, 0)).collect::<Result<Vec<_>>>();
        Ok(PrefixCache {
            keys: pick(&self.keys)?,
            values: pick(&self.values)?,
            bias: self.bias.index_select(idx, 0)?,
            assist: self.assist.index_select(idx, 0)?,
            slot_positions: self.slot_positions.index_select(idx, 0)?,
        })
    }
}

/// (b, n, heads · hd) → (b, heads, n, hd).
fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, n, d) = x.dims3()?;
    x.reshape((b, n, heads, d / heads))?.transpose(1, 2)?.contiguous()
}

/// (b, heads, n, hd) → (b, n, heads · hd).
fn merge_heads(x: &Tensor) -> Result<Tensor> {
    let (b, heads, n, hd) = x.dims4()?;
    x.transpose(1, 2)?.reshape((b, n, heads * hd))
}

/// The attention weights of queries q (b, h, n, hd) over key scores (b, h, n, m).
fn attention_weights(q: &Tensor, scores: &Tensor, bias: &Tensor) -> Result<Tensor> {
    masked_softmax(scores, bias, 1.0 / (q.dim(3)? as f32).sqrt())
}

/// q: (b, h, n, hd) over k/v: (b, h, m, hd), bias broadcastable to (b, h, n, m) → (b, h, n, hd).
fn attention(q: &Tensor, k: &Tensor, v: &Tensor, bias: &Tensor) -> Result<Tensor> {
    attention_weights(q, &q.matmul(&k.t()?)?, bias)?.matmul(v)
}

/// Additive attention bias from a (b, m) 0/1 mask: 0 where allowed, −1e9 elsewhere.
fn key_bias(mask: &Tensor) -> Result<Tensor> {
    ((mask - 1.0)? * 1e9)?.unsqueeze(1)?.unsqueeze(1)
}

/// A linear layer (in → out) drawn as PyTorch's `nn.Linear` draws it: weights and biases
/// U(±1/√fan_in). candle_nn's own `linear` draws Kaiming normal weights about 2.4 times wider,
/// from which the reader learned more slowly (docs/policy.md, "Training").
fn dense(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> Result<Linear> {
    let bound = 1.0 / (in_dim as f64).sqrt();
    let draw = candle_nn::Init::Uniform { lo: -bound, up: bound };
    let weight = vb.get_with_hints((out_dim, in_dim), "weight", draw)?;
    let bias = if bias { Some(vb.get_with_hints(out_dim, "bias", draw)?) } else { None };
    Ok(Linear::new(weight, bias))
}

struct Block {
    ln1: LayerNorm,
    qkv: Linear,
    out: Linear,
    ln2: LayerNorm,
    up: Linear,
    down: Linear,
    heads: usize,
}

impl Block {
    fn new(vb: VarBuilder, cfg: &Config) -> Result<Self> {
        let d = cfg.hidden;
        Ok(Block {
            ln1: layer_norm(d, 1e-5, vb.pp("ln1"))?,
            qkv: dense(d, 3 * d, true, vb.pp("qkv"))?,
            out: dense(d, d, true, vb.pp("out"))?,
            ln2: layer_norm(d, 1e-5, vb.pp("ln2"))?,
            up: dense(d, cfg.ffn, true, vb.pp("up"))?,
            down: dense(cfg.ffn, d, true, vb.pp("down"))?,
            heads: cfg.heads,
        })
    }

    /// x: (b, n, d) → its queries, keys and values, each (b, heads, n, hd), in one copy.
    fn qkv(&self, x: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let (b, n, d) = x.dims3()?;
        let qkv = self.qkv.forward(&self.ln1.forward(x)?)?; // (b, n, 3d)
        let qkv = qkv.reshape((b, n, 3, self.heads, d / self.heads))?.permute((2, 0, 3, 1, 4))?.contiguous()?;
        Ok((qkv.get(0)?, qkv.get(1)?, qkv.get(2)?))
    }

    /// The block's output for `x` given its attention output per head (b, heads, n, hd).
    fn finish(&self, x: &Tensor, attended: &Tensor) -> Result<Tensor> {
        let x = (x + self.out.forward(&merge_heads(attended)?)?)?;
        // SiLU, not GELU: on this CPU GELU costs more than the block's matmuls.
        let h = self.down.forward(&silu(&self.up.forward(&self.ln2.forward(&x)?)?)?)?;
        x + h
    }

    /// x: (b, T, d) → (output, its keys, its values (b, heads, T, hd)).
    fn forward(&self, x: &Tensor, bias: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let (q, k, v) = self.qkv(x)?;
        Ok((self.finish(x, &attention(&q, &k, &v, bias)?)?, k, v))
    }

    /// The slots x: (b, K, d) over the cached context keys/values (b, heads, Tc, hd) and their
    /// own. The scores against both sit side by side for one softmax, and the two value sums
    /// are added: joining the keys instead copied the whole context cache on every step.
    fn forward_cached(&self, x: &Tensor, k_ctx: &Tensor, v_ctx: &Tensor, bias: &Tensor) -> Result<Tensor> {
        let (q, k, v) = self.qkv(x)?;
        let (tc, slots) = (k_ctx.dim(2)?, k.dim(2)?);
        let scores = Tensor::cat(&[q.matmul(&k_ctx.t()?)?, q.matmul(&k.t()?)?], 3)?; // (b, h, K, Tc + K)
        let w = attention_weights(&q, &scores, bias)?;
        let attended = (w.narrow(3, 0, tc)?.matmul(v_ctx)? + w.narrow(3, tc, slots)?.matmul(&v)?)?;
        self.finish(x, &attended)
    }
}

/// φ, the masked cross-attention and the zero-initialised gated residual.
struct MemoryAdapter {
    phi1: Linear,
    phi2: Linear,
    wq: Linear,
    wk: Linear,
    wv: Linear,
    wo: Linear,
    wg: Linear,
    heads: usize,
}

impl MemoryAdapter {
    fn new(vb: VarBuilder, cfg: &Config) -> Result<Self> {
        let d = cfg.hidden;
        let zero = candle_nn::Init::Const(0.0);
        Ok(MemoryAdapter {
            phi1: dense(cfg.slot_width(), d, true, vb.pp("phi1"))?,
            phi2: dense(d, d, true, vb.pp("phi2"))?,
            wq: dense(d, d, false, vb.pp("wq"))?,
            wk: dense(d, d, false, vb.pp("wk"))?,
            wv: dense(d, d, false, vb.pp("wv"))?,
            wo: Linear::new(vb.pp("wo").get_with_hints((d, d), "weight", zero)?, None),
            wg: Linear::new(
                vb.pp("wg").get_with_hints((d, d), "weight", zero)?,
                Some(vb.pp("wg").get_with_hints(d, "bias", zero)?),
            ),
            heads: cfg.memory_heads,
        })
    }

    /// z: (b, P, d), slots: (b, S, w), valid: (b, S) → Z̃ (b, P, d).
    fn forward(&self, z: &Tensor, slots: &Tensor, valid: &Tensor) -> Result<Tensor> {
        let e = self.phi2.forward(&silu(&self.phi1.forward(slots)?)?)?; // (b, S, d)
        let heads = |t: Tensor| split_heads(&t, self.heads);
        let (q, k, v) = (heads(self.wq.forward(z)?)?, heads(self.wk.forward(&e)?)?, heads(self.wv.forward(&e)?)?);
        let c = merge_heads(&attention(&q, &k, &v, &key_bias(valid)?)?)?;
        // A UAV with an empty memory retrieves nothing (not a uniform mix of empty slots).
        let any = valid.max_keepdim(1)?.unsqueeze(2)?; // (b, 1, 1)
        let c = c.broadcast_mul(&any)?;
        let gate = (self.wg.forward(z)?.tanh()? + 1.0)?;
        // Every image token is valid here (fixed-size frames), so M_img = 1.
        z + (gate * self.wo.forward(&c)?)?
    }
}

/// The policy network of the module doc: patch stem and projection, memory adapter, token,
/// position and mark embeddings, pre-LN blocks and the LM head.
pub struct DreamFlyPolicy {
    patch_embed: Linear,
    project: Linear,
    adapter: Option<MemoryAdapter>,
    tokens: Embedding,
    positions: Embedding,
    /// Each executed action's place in its leg, and its leg's index (`tokens::run_marks`).
    run_place: Embedding,
    run_leg: Embedding,
    /// Each word's clause (`text::clauses`).
    clauses: Embedding,
    /// The text encoder's features into the token stream (encoder path only).
    text_in: Option<Linear>,
    blocks: Vec<Block>,
    ln_f: LayerNorm,
    lm_head: Linear,
    /// The sizes it was built with.
    pub cfg: Config,
}

impl DreamFlyPolicy {
    /// The network for `cfg` under `vb`, which is validated first.
    pub fn new(vb: VarBuilder, cfg: &Config) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        let d = cfg.hidden;
        let v = cfg.vocab().len();
        let blocks = (0..cfg.layers).map(|i| Block::new(vb.pp(format!("blocks.{i}")), cfg)).collect::<Result<_>>()?;
        Ok(DreamFlyPolicy {
            patch_embed: dense(3 * cfg.patch * cfg.patch, d, true, vb.pp("patch_embed"))?,
            project: dense(d + cfg.router_dim + 1, d, true, vb.pp("project"))?,
            adapter: match cfg.memory {
                MemoryReading::GatedCrossAttention => Some(MemoryAdapter::new(vb.pp("memory"), cfg)?),
                MemoryReading::None => None,
            },
            tokens: embedding(v, d, vb.pp("tokens"))?,
            positions: embedding(cfg.max_len(), d, vb.pp("positions"))?,
            run_place: embedding(MAX_PLACE + 1, d, vb.pp("run_place"))?,
            run_leg: embedding(MAX_LEG + 1, d, vb.pp("run_leg"))?,
            clauses: embedding(MAX_CLAUSE + 1, d, vb.pp("clause"))?,
            text_in: match cfg.text.width() {
                0 => None,
                width => Some(dense(width, d, false, vb.pp("text_in"))?),
            },
            blocks,
            ln_f: layer_norm(d, 1e-5, vb.pp("ln_f"))?,
            lm_head: dense(d, v, true, vb.pp("lm_head"))?,
            cfg: cfg.clone(),
        })
    }

    /// Z̃_t (b, P, d): computed once per decision, reused by every denoising step.
    pub fn encode_context(&self, x: &Inputs) -> Result<Tensor> {
        let (b, c, h, w) = x.pixels.dims4()?;
        let p = self.cfg.patch;
        let (ph, pw) = (h / p, w / p);
        let patches =
            x.pixels.reshape((b, c, ph, p, pw, p))?.permute((0, 2, 4, 1, 3, 5))?.reshape((b, ph * pw, c * p * p))?; // (b, P, 3p²)
        let stem = silu(&self.patch_embed.forward(&patches)?)?; // (b, P, d)
        let z = self.project.forward(&Tensor::cat(&[&stem, &x.cells], 2)?)?; // (b, P, d)
        match &self.adapter {
            Some(a) => a.forward(&z, &x.slots, &x.slot_valid),
            None => Ok(z),
        }
    }

    /// Token embeddings (b, L, d) with their marks' embeddings added.
    fn embed(&self, ids: &Tensor, marks: &Marks) -> Result<Tensor> {
        // The same order of additions as the checkpoints were trained with (bit-identity).
        let x = ((self.tokens.forward(ids)? + self.run_place.forward(&marks.place)?)?
            + self.run_leg.forward(&marks.leg)?)?;
        x + self.clauses.forward(&marks.clause)?
    }

    /// [`Self::embed`] of a token row with, on the encoder path, the projected text features
    /// added (the action slots carry none, so their pass does not call this).
    fn embed_row(&self, ids: &Tensor, marks: &Marks, text: Option<&Tensor>) -> Result<Tensor> {
        let x = self.embed(ids, marks)?;
        match (&self.text_in, text) {
            (Some(project), Some(features)) => x + project.forward(features)?,
            (None, None) => Ok(x),
            (Some(_), None) => candle_core::bail!("this policy reads the text encoder's features; none were given"),
            (None, Some(_)) => candle_core::bail!("this policy reads word ids; text encoder features were given"),
        }
    }

    /// Context and tokens concatenated, with position embeddings: (b, T, d).
    fn sequence(&self, context: &Tensor, words: &Tensor, positions: &Tensor) -> Result<Tensor> {
        let total = context.dim(1)? + words.dim(1)?;
        if total > self.cfg.max_len() {
            candle_core::bail!("sequence of {total} positions exceeds max_len {}", self.cfg.max_len());
        }
        Tensor::cat(&[context, words], 1)? + self.positions.forward(positions)? // (b, T, d)
    }

    /// Full-vocabulary logits at the K query positions: (b, K, |V|).
    pub fn forward(&self, context: &Tensor, t: &Tokens) -> Result<Tensor> {
        let (b, _, d) = context.dims3()?;
        let words = self.embed_row(&t.ids, &t.marks, t.text.as_ref())?; // (b, L, d)
        let mut x = self.sequence(context, &words, &t.positions)?;
        let total = x.dim(1)?;
        let bias = key_bias(&t.key_mask)?.broadcast_add(&t.structure)?;
        for blk in &self.blocks {
            x = blk.forward(&x, &bias)?.0;
        }
        let picked = x.reshape((b * total, d))?.index_select(&t.queries, 0)?; // (b·K, d)
        let logits = self.lm_head.forward(&self.ln_f.forward(&picked)?)?;
        logits.reshape((b, self.cfg.k, self.cfg.vocab().len()))
    }

    /// The context pass of the prefix-cached variant: once per decision.
    pub fn encode_prefix(&self, context: &Tensor, t: &ContextTokens) -> Result<PrefixCache> {
        let (b, _, d) = context.dims3()?;
        let words = self.embed_row(&t.ids, &t.marks, t.text.as_ref())?; // (b, Lc, d)
        let mut x = self.sequence(context, &words, &t.positions)?; // (b, Tc, d)
        let total = x.dim(1)?;
        let bias = key_bias(&t.key_mask)?;
        let structured = bias.broadcast_add(&t.structure)?;
        let (mut keys, mut values) = (Vec::new(), Vec::new());
        for blk in &self.blocks {
            let (out, k, v) = blk.forward(&x, &structured)?;
            keys.push(k);
            values.push(v);
            x = out;
        }
        let assist = x.reshape((b * total, d))?.index_select(&t.assist_index, 0)?.unsqueeze(1)?; // (b, 1, d)
        Ok(PrefixCache { keys, values, bias, assist, slot_positions: t.slot_positions.clone() })
    }

    /// One denoising step of the prefix-cached variant: slot ids (b, K) → logits (b, K, |V|).
    pub fn forward_slots(&self, cache: &PrefixCache, slot_ids: &Tensor) -> Result<Tensor> {
        let (b, k) = slot_ids.dims2()?;
        // The slots are no executed actions and no words: their marks are 0.
        let zero = Tensor::zeros((b, k), DType::U32, slot_ids.device())?;
        let none = Marks { place: zero.clone(), leg: zero.clone(), clause: zero };
        let mut x = (self.embed(slot_ids, &none)? + self.positions.forward(&cache.slot_positions)?)?; // (b, K, d)
        // Slots see every valid context key and each other.
        let open = Tensor::zeros((b, 1, 1, k), cache.bias.dtype(), cache.bias.device())?;
        let bias = Tensor::cat(&[&cache.bias, &open], 3)?;
        for (blk, (kc, vc)) in self.blocks.iter().zip(cache.keys.iter().zip(&cache.values)) {
            x = blk.forward_cached(&x, kc, vc, &bias)?;
        }
        // Shifted: [ASSIST] predicts slot 0, slot h − 1 predicts slot h.
        let picked =
            if k == 1 { cache.assist.clone() } else { Tensor::cat(&[&cache.assist, &x.narrow(1, 0, k - 1)?], 1)? }; // (b, K, d)
        self.lm_head.forward(&self.ln_f.forward(&picked)?)
    }
}

impl DreamFlyPolicy {
    /// The text-only reader's pass (`dreamfly lab train reader`): token rows without a frame,
    /// ids, marks and position ids (b, L), the text features as in [`Tokens`], key mask (b, L),
    /// structure (b, 1, L, L), and the flat indices b·L + i of the positions to read (n) →
    /// full-vocabulary logits (n, |V|).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_routes(
        &self,
        ids: &Tensor,
        marks: &Marks,
        text: Option<&Tensor>,
        positions: &Tensor,
        key_mask: &Tensor,
        structure: &Tensor,
        reads: &Tensor,
    ) -> Result<Tensor> {
        let (b, l) = ids.dims2()?;
        let mut x = (self.embed_row(ids, marks, text)? + self.positions.forward(positions)?)?; // (b, L, d)
        let bias = key_bias(key_mask)?.broadcast_add(structure)?;
        for blk in &self.blocks {
            x = blk.forward(&x, &bias)?.0;
        }
        let picked = x.reshape((b * l, self.cfg.hidden))?.index_select(reads, 0)?; // (n, d)
        self.lm_head.forward(&self.ln_f.forward(&picked)?)
    }
}

/// Box-filters an RGB8 frame down to `side`×`side` (the cache and the planner both store
/// this, so training and flight see the same rounding).
pub fn downsample_rgb(rgb: &[u8], width: u32, height: u32, side: usize) -> std::result::Result<Vec<u8>, String> {
    let (w, h) = (width as usize, height as usize);
    if side == 0 || w % side != 0 || h % side != 0 || rgb.len() != w * h * 3 {
        return Err(format!("frame {w}×{h} ({} bytes) cannot be reduced to {side}×{side}", rgb.len()));
    }
    let (fx, fy) = (w / side, h / side);
    let n = (fx * fy) as u32;
    let mut out = Vec::with_capacity(side * side * 3);
    for y in 0..side {
        for x in 0..side {
            for ch in 0..3 {
                let mut s = 0u32;
                for dy in 0..fy {
                    let row = (y * fy + dy) * w;
                    for dx in 0..fx {
                        s += rgb[(row + x * fx + dx) * 3 + ch] as u32;
                    }
                }
                out.push(((s + n / 2) / n) as u8);
            }
        }
    }
    Ok(out)
}

/// `side`×`side` RGB8 frames, concatenated → (b, 3, side, side) in [−0.5, 0.5].
pub fn pixel_tensor(frames: &[u8], side: usize, device: &Device) -> Result<Tensor> {
    let per = side * side * 3;
    if per == 0 || !frames.len().is_multiple_of(per) {
        candle_core::bail!("{} bytes are not a whole number of {side}×{side} RGB frames", frames.len());
    }
    let b = frames.len() / per;
    let x: Vec<f32> = frames.iter().map(|&v| v as f32 / 255.0 - 0.5).collect();
    Tensor::from_vec(x, (b, side, side, 3), device)?.permute((0, 3, 1, 2))?.contiguous()?.to_dtype(DType::F32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;

    use crate::kernels::max_diff;
    use crate::policy::features::Context;

    fn tiny() -> Config {
        Config {
            max_text: 16,
            hidden: 16,
            heads: 2,
            layers: 1,
            ffn: 32,
            image_size: 8,
            patch: 4,
            router_dim: 4,
            slots: 3,
            memory_heads: 2,
            k: 2,
            history: 2,
            ..Config::default_for_vocab(12)
        }
    }

    #[test]
    fn the_adapter_starts_as_the_identity() {
        let cfg = tiny();
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let model = DreamFlyPolicy::new(VarBuilder::from_varmap(&varmap, DType::F32, &dev), &cfg).unwrap();
        let x = Inputs {
            pixels: Tensor::rand(-0.5f32, 0.5, (2, 3, 8, 8), &dev).unwrap(),
            cells: Tensor::rand(0f32, 1.0, (2, 4, 5), &dev).unwrap(),
            slots: Tensor::rand(0f32, 1.0, (2, 3, 10), &dev).unwrap(),
            slot_valid: Tensor::new(&[[1f32, 0., 1.], [0., 0., 0.]], &dev).unwrap(),
        };
        let with = model.encode_context(&x).unwrap();
        let no_mem = DreamFlyPolicy { adapter: None, ..model };
        let without = no_mem.encode_context(&x).unwrap();
        let diff = max_diff(&with, &without);
        assert_eq!(diff, 0.0);
    }

    /// The weight scale on a layer wide enough to measure (ffn → hidden, fan-in 256), the
    /// bound of PyTorch's uniform draw, and the zero gate.
    #[test]
    fn linear_layers_are_drawn_as_pytorch_draws_them() {
        let cfg = Config { hidden: 32, heads: 2, memory_heads: 2, ffn: 256, ..tiny() };
        let varmap = VarMap::new();
        DreamFlyPolicy::new(VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu), &cfg).unwrap();
        let data = varmap.data().lock().unwrap();
        let values = |name: &str| data[name].as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let down = values("blocks.0.down.weight");
        let std = (down.iter().map(|w| w * w).sum::<f32>() / down.len() as f32).sqrt();
        let widest = down.iter().fold(0f32, |m, w| m.max(w.abs()));
        let gate = values("memory.wo.weight").iter().fold(0f32, |m, w| m.max(w.abs()));
        // 32 × 256 draws: the sample std is within a few per cent of the true one.
        assert!((std / (1.0f32 / (3.0 * 256.0)).sqrt() - 1.0).abs() < 0.05, "std {std}");
        assert!(widest <= 1.0 / 16.0);
        assert_eq!(gate, 0.0);
    }

    /// A model of `cfg` whose memory adapter has random weights: the zero-initialised adapter
    /// would hide memory bugs.
    fn live_adapter_model(cfg: &Config) -> (VarMap, DreamFlyPolicy) {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let model = DreamFlyPolicy::new(VarBuilder::from_varmap(&varmap, DType::F32, &dev), cfg).unwrap();
        for (name, var) in varmap.data().lock().unwrap().iter() {
            if name.starts_with("memory.w") {
                var.set(&Tensor::rand(-0.3f32, 0.3, var.shape(), &dev).unwrap()).unwrap();
            }
        }
        (varmap, model)
    }

    /// Random inputs for `tiny()`-sized models, one row per slot-validity row.
    fn random_inputs(valid: &[[f32; 3]]) -> Inputs {
        let (dev, b) = (Device::Cpu, valid.len());
        Inputs {
            pixels: Tensor::rand(-0.5f32, 0.5, (b, 3, 8, 8), &dev).unwrap(),
            cells: Tensor::rand(0f32, 1.0, (b, 4, 5), &dev).unwrap(),
            slots: Tensor::rand(0f32, 1.0, (b, 3, 10), &dev).unwrap(),
            slot_valid: Tensor::from_vec(valid.concat(), (b, 3), &dev).unwrap(),
        }
    }

    #[test]
    fn the_prefix_cache_is_exact_and_each_kind_of_mark_is_read() {
        use crate::policy::features::tokens;
        let cfg = Config { k: 3, layers: 2, ..tiny() };
        let (model, words, state) = prefix_cache_matches_the_full_pass(&cfg);
        let dev = Device::Cpu;
        let ctx = model.encode_context(&random_inputs(&[[1., 0., 1.], [0., 1., 0.]])).unwrap();
        let words: Vec<&Context> = words.iter().collect();
        let t = tokens(&cfg, &words, &state, &dev).unwrap();
        let with = model.forward(&ctx, &t).unwrap();
        let zero = t.marks.clause.zeros_like().unwrap();
        let without = |place: bool, clause: bool| {
            let marks = Marks {
                place: if place { t.marks.place.clone() } else { zero.clone() },
                leg: if place { t.marks.leg.clone() } else { zero.clone() },
                clause: if clause { t.marks.clause.clone() } else { zero.clone() },
            };
            let unmarked = Tokens { marks, ..tokens(&cfg, &words, &state, &dev).unwrap() };
            max_diff(&with, &model.forward(&ctx, &unmarked).unwrap())
        };
        assert!(without(true, false) > 1e-4, "the clause marks changed nothing");
        assert!(without(false, true) > 1e-4, "the run marks changed nothing");
    }

    type Decisions = (DreamFlyPolicy, Vec<Context>, Vec<Vec<Option<dreamfly_proto::Action>>>);

    /// Checks the prefix-cached pass against the full one on two decisions of `cfg`; returns the
    /// model and the decisions' token inputs.
    fn prefix_cache_matches_the_full_pass(cfg: &Config) -> Decisions {
        use crate::policy::features::{context_tokens, context_words, slot_ids, tokens};
        use dreamfly_proto::Action;
        let cfg = cfg.clone();
        let dev = Device::Cpu;
        let (_varmap, model) = live_adapter_model(&cfg);
        let x = random_inputs(&[[1., 0., 1.], [0., 1., 0.]]);
        let ctx = model.encode_context(&x).unwrap();
        // Different instruction lengths (padding), histories and a partly resolved chunk.
        let raw: [&[u32]; 2] = [&[4, 5, 6, 7, 8], &[9, 4]];
        let acted: [&[Action]; 2] = [&[Action::Up, Action::TurnLeft, Action::Forward9], &[]];
        // Two clauses in the first instruction, one in the second.
        let clauses: [&[u32]; 2] = [&[1, 1, 2, 2, 2], &[1, 1]];
        let owned: Vec<Context> = (0..2).map(|i| context_words(&cfg, raw[i], clauses[i], acted[i]).unwrap()).collect();
        let words: Vec<&Context> = owned.iter().collect();
        let state = vec![
            vec![None, Some(dreamfly_proto::Action::TurnLeft), None],
            vec![Some(dreamfly_proto::Action::Up), None, None],
        ];
        let full = model.forward(&ctx, &tokens(&cfg, &words, &state, &dev).unwrap()).unwrap();
        let cache = model.encode_prefix(&ctx, &context_tokens(&cfg, &words, &dev).unwrap()).unwrap();
        let cached = model.forward_slots(&cache, &slot_ids(&cfg, &state, &dev).unwrap()).unwrap();
        let diff = max_diff(&full, &cached);
        assert!(diff < 1e-4, "prefix cache vs full pass: {diff}");
        // Row selection (the sampler re-runs only changed rows) picks the same logits.
        let one = cache.select(&Tensor::new(&[1u32], &dev).unwrap()).unwrap();
        let row = model.forward_slots(&one, &slot_ids(&cfg, &state[1..], &dev).unwrap()).unwrap();
        let diff = max_diff(&row, &cached.narrow(0, 1, 1).unwrap());
        assert!(diff < 1e-5, "{diff}");
        // Each row encoded alone at its own length, then stacked: the same logits.
        let alone: Vec<PrefixCache> = (0..2)
            .map(|i| {
                let t = context_tokens(&cfg, &words[i..i + 1], &dev).unwrap();
                model.encode_prefix(&ctx.narrow(0, i, 1).unwrap(), &t).unwrap()
            })
            .collect();
        let stacked = PrefixCache::stack(&alone).unwrap();
        let per_row = model.forward_slots(&stacked, &slot_ids(&cfg, &state, &dev).unwrap()).unwrap();
        let diff = max_diff(&per_row, &cached);
        assert!(diff < 1e-4, "stacked per-row caches: {diff}");
        (model, owned, state)
    }

    #[test]
    fn queries_and_keys_get_gradients() {
        use crate::policy::features::{context_words, tokens};
        let cfg = tiny();
        let dev = Device::Cpu;
        let (varmap, model) = live_adapter_model(&cfg);
        let x = random_inputs(&[[1., 1., 0.]]);
        let words = context_words(&cfg, &[4, 5, 6], &[1, 1, 2], &[dreamfly_proto::Action::Up]).unwrap();
        let t = tokens(&cfg, &[&words], &[vec![None; cfg.k]], &dev).unwrap();
        let logits = model.forward(&model.encode_context(&x).unwrap(), &t).unwrap();
        let grads = logits.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let data = varmap.data().lock().unwrap();
        let norm = |name: &str, from: usize, len: usize| {
            let g = grads.get(data[name].as_tensor()).unwrap_or_else(|| panic!("{name} has no gradient"));
            g.narrow(0, from, len).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap()
        };
        let d = cfg.hidden;
        // The fused projection's rows: queries 0..d, keys d..2d (candle-nn's softmax gave both 0).
        assert!(norm("blocks.0.qkv.weight", 0, d) > 0.0, "self-attention queries");
        assert!(norm("blocks.0.qkv.weight", d, d) > 0.0, "self-attention keys");
        assert!(norm("memory.wq.weight", 0, d) > 0.0, "memory queries");
        assert!(norm("memory.wk.weight", 0, d) > 0.0, "memory keys");
        // Below every layer norm (candle-nn's gave nothing under the final one a gradient).
        assert!(norm("patch_embed.weight", 0, d) > 0.0, "patch stem");
        assert!(norm("tokens.weight", 0, cfg.vocab().len()) > 0.0, "token embeddings");
        assert!(norm("blocks.0.ln1.weight", 0, d) > 0.0, "a block's norm");
    }

    /// The text encoder's path: features at the pieces' places reach the logits, the prefix
    /// cache stays exact with them, and a context without them is refused.
    #[test]
    fn the_encoder_path_reads_features_and_the_prefix_cache_stays_exact() {
        use crate::policy::features::{context_tokens, context_words, slot_ids, tokens};
        use std::sync::Arc;
        let width = 6;
        let text = TextInput::Encoder { name: "test".into(), sha256: "00".into(), width };
        let cfg = Config { word_vocab: 2, k: 3, text, ..tiny() };
        let dev = Device::Cpu;
        let (_varmap, model) = live_adapter_model(&cfg);
        let ctx = model.encode_context(&random_inputs(&[[1., 0., 1.], [0., 1., 0.]])).unwrap();
        let features =
            |n: usize, seed: f32| -> Arc<[f32]> { (0..n * width).map(|i| (i as f32 * seed).sin()).collect() };
        let a = context_words(&cfg, &[1, 1, 1], &[1, 1, 2], &[dreamfly_proto::Action::Up]).unwrap();
        let b = context_words(&cfg, &[1, 1], &[1, 1], &[]).unwrap();
        let owned = [a.clone().with_text(Some(features(3, 0.7))), b.with_text(Some(features(2, 1.3)))];
        let contexts: Vec<&Context> = owned.iter().collect();
        let state = vec![vec![None; 3], vec![Some(dreamfly_proto::Action::TurnLeft), None, None]];
        let full = model.forward(&ctx, &tokens(&cfg, &contexts, &state, &dev).unwrap()).unwrap();
        let cache = model.encode_prefix(&ctx, &context_tokens(&cfg, &contexts, &dev).unwrap()).unwrap();
        let cached = model.forward_slots(&cache, &slot_ids(&cfg, &state, &dev).unwrap()).unwrap();
        assert!(max_diff(&full, &cached) < 1e-4, "prefix cache vs full pass: {}", max_diff(&full, &cached));
        let other = [a.clone().with_text(Some(features(3, 2.9))), owned[1].clone()];
        let other: Vec<&Context> = other.iter().collect();
        let changed = model.forward(&ctx, &tokens(&cfg, &other, &state, &dev).unwrap()).unwrap();
        assert!(max_diff(&full, &changed) > 1e-4, "the features changed nothing");
        let bare = [a.clone(), owned[1].clone()];
        let bare: Vec<&Context> = bare.iter().collect();
        assert!(tokens(&cfg, &bare, &state, &dev).is_err(), "a context without features is refused");
        let short = [a.with_text(Some(features(2, 0.7))), owned[1].clone()];
        let short: Vec<&Context> = short.iter().collect();
        assert!(tokens(&cfg, &short, &state, &dev).is_err(), "features that do not fit the pieces are refused");
    }

    #[test]
    fn bad_configs_are_refused() {
        let mut cfg = tiny();
        cfg.k = 0;
        assert!(cfg.validate().unwrap_err().contains("k"));
        let mut cfg = tiny();
        cfg.heads = 3;
        assert!(cfg.validate().is_err());
        assert!(tiny().validate().is_ok());
        assert!(Config { history: 0, ..tiny() }.validate().unwrap_err().contains("history"));
        assert!(Config { history: 65, ..tiny() }.validate().unwrap_err().contains("history"));
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        assert!(DreamFlyPolicy::new(vb, &Config { k: 0, ..tiny() }).is_err());
    }

    #[test]
    fn pixels_are_box_filtered() {
        let rgb = [[255u8, 0, 0], [255, 0, 0], [255, 2, 0], [255, 0, 0]].concat(); // 2×2
        let small = downsample_rgb(&rgb, 2, 2, 1).unwrap();
        assert_eq!(small, vec![255, 1, 0]);
        let t = pixel_tensor(&small, 1, &Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[1, 3, 1, 1]);
        assert_eq!(t.flatten_all().unwrap().to_vec1::<f32>().unwrap()[0], 0.5);
        assert!(downsample_rgb(&rgb, 2, 2, 3).is_err());
        assert!(pixel_tensor(&small[..2], 1, &Device::Cpu).is_err());
    }
}
