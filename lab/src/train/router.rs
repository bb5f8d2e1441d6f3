//! Trains the default router once, contrastively, on simulator renders.
//!
//! Data: frames along expert routes of the training cities, rendered with instance ids. A
//! cell's label for a landmark phrase is positive when that landmark covers at least
//! `POSITIVE_SHARE` of the cell, ignored when it covers less but some, negative otherwise.
//! Phrases are fresh random attribute subsets of the landmark's description each time
//! (`describe_landmark`), plus windows of instruction text that name no landmark, which are
//! negative for every cell (so filler words never light anything up). Loss: SigLIP-style
//! sigmoid cross-entropy over every (cell, phrase) pair in the batch, positives up-weighted.
//! Quality is measured on held-out frames: landmark-phrase → cell ROC AUC and top-1 hit rate.

use crate::train::init::SeededVarMap;
use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use dreamfly_cloud::memory::dual_encoder::{Config, DualEncoder};
use dreamfly_cloud::memory::router::{DualEncoderRouter, ROUTER_FORMAT, RouterMeta, image_tensor, window_tensors};
use dreamfly_cloud::text::{self, Vocab};
use dreamfly_sim::city::{City, Landmark, LandmarkKind, Style};
use dreamfly_sim::dataset::Episode;
use dreamfly_sim::instructions::{describe_landmark, type_words};
use dreamfly_sim::palette::{ColorName, LANDMARK_COLORS};
use dreamfly_sim::render::{Camera, render};
use dreamfly_sim::splits::{self, EnvGroup, SplitSpec};
use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// A landmark must cover this share of a cell for the cell to be a positive.
pub const POSITIVE_SHARE: f32 = 0.25;
const POSITIVE_WEIGHT: f32 = 8.0;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub train_seeds: Vec<u64>,
    pub routes_per_env: usize,
    /// Every how many decisions a frame is taken.
    pub frame_every: usize,
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    pub region_threshold: f32,
    /// Held-out frames for the quality numbers.
    pub eval_routes_per_env: usize,
}

impl TrainConfig {
    /// The shipped router: about five minutes on two cores.
    pub fn default_preset() -> Self {
        TrainConfig {
            train_seeds: (0..20).collect(),
            routes_per_env: 24,
            frame_every: 3,
            steps: 1500,
            batch: 32,
            lr: 3e-3,
            seed: 7,
            region_threshold: 0.5,
            eval_routes_per_env: 6,
        }
    }

    /// For tests: seconds.
    pub fn tiny_preset() -> Self {
        TrainConfig {
            train_seeds: vec![0],
            routes_per_env: 3,
            steps: 12,
            batch: 8,
            eval_routes_per_env: 1,
            ..Self::default_preset()
        }
    }
}

/// One training or evaluation frame.
struct Frame {
    rgb: Vec<u8>,
    /// Per landmark (env-qualified key) in view: its share of each cell.
    shares: BTreeMap<(usize, u32), Vec<f32>>,
    env: usize,
    /// Index of the episode it was rendered from.
    episode: usize,
}

fn cell_shares(instance: &[u32], size: usize, grid: usize, city: &City) -> BTreeMap<u32, Vec<f32>> {
    let cell = size / grid;
    let mut out: BTreeMap<u32, Vec<f32>> = BTreeMap::new();
    for (k, &id) in instance.iter().enumerate() {
        if city.landmark_by_instance(id).is_none() {
            continue;
        }
        let (y, x) = (k / size, k % size);
        let g = (y / cell) * grid + x / cell;
        out.entry(id).or_insert_with(|| vec![0.0; grid * grid])[g] += 1.0 / (cell * cell) as f32;
    }
    out
}

fn frames_for(cities: &[City], episodes: &[Episode], cfg: &TrainConfig, model: &Config) -> Vec<Frame> {
    let env_of: BTreeMap<String, usize> =
        cities.iter().enumerate().map(|(i, c)| (splits::env_name(&c.spec), i)).collect();
    let mut out = Vec::new();
    for (episode, e) in episodes.iter().enumerate() {
        let Some(&env) = env_of.get(&e.env) else { continue };
        for pose in e.poses.iter().step_by(cfg.frame_every.max(1)) {
            let f = render(
                &cities[env],
                &Camera::new(*pose, e.pitch_deg(), model.image_size as u32, model.image_size as u32),
            );
            let shares = cell_shares(&f.instance, model.image_size, model.grid, &cities[env])
                .into_iter()
                .filter(|(_, s)| s.iter().any(|v| *v >= POSITIVE_SHARE))
                .map(|(id, s)| ((env, id), s))
                .collect();
            out.push(Frame { rgb: f.rgb, shares, env, episode });
        }
    }
    out
}

fn episodes(style: Style, seeds: &[u64], routes: usize, route_seed: u64) -> (Vec<City>, Vec<Episode>) {
    let spec = SplitSpec {
        name: "router".into(),
        routes_per_env: routes,
        route_seed,
        envs: vec![EnvGroup { style, seeds: seeds.to_vec() }],
        ..Default::default()
    };
    let cities = spec.cities().into_iter().map(City::generate).collect();
    (cities, splits::generate(&spec, &|| {}).remove(0).episodes)
}

/// True when the window's words name `l`: every word of one of its type nouns is there and,
/// if the window names a landmark colour at all, it names `l`'s. This is how instruction
/// windows get their labels: the generator describes landmarks with exactly these words.
fn describes(window: &[String], l: &Landmark) -> bool {
    let has = |w: &str| window.iter().any(|x| x == w);
    let named = type_words(l.kind).iter().any(|noun| text::words(noun).all(|w| has(&w)));
    let colours: Vec<&str> = LANDMARK_COLORS
        .iter()
        .chain(&[ColorName::Green, ColorName::Blue])
        .map(|c| c.word())
        .filter(|c| has(c))
        .collect();
    named && (colours.is_empty() || colours.contains(&l.color.word()))
}

/// True when the window names no landmark type at all: background text.
fn names_no_landmark(window: &[String]) -> bool {
    let has = |w: &str| window.iter().any(|x| x == w);
    !LandmarkKind::ALL.iter().flat_map(|k| type_words(*k)).any(|noun| text::words(noun).all(|w| has(&w)))
}

/// Progress of a training run.
pub struct TrainProgress {
    pub step: usize,
    pub steps: usize,
    pub loss: f32,
}

/// Held-out retrieval quality.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RouterEval {
    pub frames: usize,
    pub queries: usize,
    /// Landmark phrase → cell ROC AUC, positives vs. all other cells, pooled.
    pub auc: f64,
    /// Share of queries whose most relevant cell is a positive.
    pub top1: f64,
    /// The same two numbers with the route's whole instruction as the query and its goal
    /// landmark as the positive: what the memory actually sees.
    pub instruction_queries: usize,
    pub instruction_auc: f64,
    pub instruction_top1: f64,
}

fn vocabulary(cities: &[City], episodes: &[Episode], rng: &mut ChaCha8Rng) -> Vocab {
    let mut texts: Vec<String> = episodes.iter().map(|e| e.instruction.clone()).collect();
    for c in cities {
        for l in &c.landmarks {
            for _ in 0..8 {
                texts.push(describe_landmark(l, rng));
            }
        }
    }
    // Numbers and rare words still matter in real instructions: keep every word seen.
    Vocab::build(texts.iter().map(String::as_str), 1)
}

/// Trains and saves the router to `out` (router.safetensors, router.json, vocab.json).
pub fn train(
    cfg: &TrainConfig,
    out: &Path,
    progress: &mut dyn FnMut(TrainProgress),
) -> Result<RouterEval, Box<dyn std::error::Error>> {
    let device = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let (cities, eps) = episodes(Style::BigCity, &cfg.train_seeds, cfg.routes_per_env, 101);
    let vocab = vocabulary(&cities, &eps, &mut rng);
    let model_cfg = Config::default_for_vocab(vocab.len());
    model_cfg.validate()?;
    let frames = frames_for(&cities, &eps, cfg, &model_cfg);
    let with_landmarks: Vec<usize> = (0..frames.len()).filter(|&i| !frames[i].shares.is_empty()).collect();
    if with_landmarks.is_empty() {
        return Err("no training frame shows a landmark".into());
    }
    let varmap = VarMap::new();
    let vb = SeededVarMap::builder(&varmap, cfg.seed, DType::F32, &device);
    let model = DualEncoder::new(vb, &model_cfg)?;
    let mut opt = AdamW::new(varmap.all_vars(), ParamsAdamW { lr: cfg.lr, weight_decay: 1e-4, ..Default::default() })?;
    let cells = model_cfg.cells();
    for step in 0..cfg.steps {
        // 3 of 4 frames show a landmark; the rest teach that nothing lights up.
        let batch: Vec<&Frame> = (0..cfg.batch)
            .map(|k| {
                if k % 4 == 3 {
                    &frames[rng.random_range(0..frames.len())]
                } else {
                    &frames[*with_landmarks.choose(&mut rng).unwrap_or(&0)]
                }
            })
            .collect();
        // Each query is a token window and the landmarks (env, instance) it is positive for.
        let mut phrases: Vec<Vec<u32>> = Vec::new();
        let mut positives: Vec<Vec<(usize, u32)>> = Vec::new();
        for f in &batch {
            for &(env, id) in f.shares.keys() {
                if let Some(l) = cities[env].landmark_by_instance(id) {
                    phrases.push(vocab.encode(&describe_landmark(l, &mut rng)));
                    positives.push(vec![(env, id)]);
                }
            }
            // Windows of the route's own instruction, labelled by the landmarks they name.
            let words: Vec<String> = text::words(&eps[f.episode].instruction).collect();
            let ids = vocab.encode(&eps[f.episode].instruction);
            let spans = text::windows(&ids, model_cfg.window, model_cfg.stride);
            let mut naming = Vec::new();
            let mut background = Vec::new();
            for (k, w) in spans.iter().enumerate() {
                // Window k starts at k·stride, except the last, which ends at the last token.
                let offset = if k + 1 == spans.len() { ids.len() - w.len() } else { k * model_cfg.stride.max(1) };
                let ww = &words[offset..offset + w.len()];
                let named: Vec<(usize, u32)> = f
                    .shares
                    .keys()
                    .copied()
                    .filter(|(env, id)| cities[*env].landmark_by_instance(*id).is_some_and(|l| describes(ww, l)))
                    .collect();
                if !named.is_empty() {
                    naming.push((w.to_vec(), named));
                } else if names_no_landmark(ww) {
                    background.push(w.to_vec());
                }
            }
            if let Some((w, named)) = naming.choose(&mut rng) {
                phrases.push(w.clone());
                positives.push(named.clone());
            }
            if let Some(w) = background.choose(&mut rng) {
                phrases.push(w.clone());
                positives.push(Vec::new());
            }
        }
        let p = phrases.len();
        let mut target = vec![0f32; batch.len() * cells * p];
        let mut weight = vec![1f32; batch.len() * cells * p];
        for (b, f) in batch.iter().enumerate() {
            for (j, keys) in positives.iter().enumerate() {
                for key in keys.iter().filter(|k| k.0 == f.env) {
                    let Some(share) = f.shares.get(key) else { continue };
                    for (c, &sh) in share.iter().enumerate() {
                        let k = (b * cells + c) * p + j;
                        if sh >= POSITIVE_SHARE {
                            target[k] = 1.0;
                            weight[k] = POSITIVE_WEIGHT;
                        } else if sh > 0.0 && target[k] == 0.0 {
                            weight[k] = 0.0;
                        }
                    }
                }
            }
        }
        let images: Vec<Tensor> = batch
            .iter()
            .map(|f| image_tensor(&f.rgb, model_cfg.image_size, model_cfg.image_size, &device))
            .collect::<Result<_, _>>()?;
        let x = Tensor::cat(&images, 0)?; // (b, 3, H, W)
        let v = model.image.forward(&x)?.reshape((batch.len() * cells, model_cfg.dim))?; // (b·cells, dim)
        let wins: Vec<&[u32]> = phrases.iter().map(|w| &w[..w.len().min(model_cfg.window)]).collect();
        let (ids, mask) = window_tensors(&wins, model_cfg.window, &device)?;
        let t = model.text.forward(&ids, &mask)?; // (p, dim)
        let logits = model.logits(&v, &t)?; // (b·cells, p)
        let y = Tensor::from_vec(target, logits.shape(), &device)?;
        let w = Tensor::from_vec(weight, logits.shape(), &device)?;
        // −[y log σ(x) + (1 − y) log(1 − σ(x))] = softplus(x) − y·x, softplus stably.
        let softplus = (logits.relu()? + (logits.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
        let per = (softplus - (&y * &logits)?)?;
        let loss = ((per * &w)?.sum_all()? / w.sum_all()?.to_scalar::<f32>()?.max(1.0) as f64)?;
        opt.backward_step(&loss)?;
        progress(TrainProgress { step: step + 1, steps: cfg.steps, loss: loss.to_scalar::<f32>()? });
    }
    std::fs::create_dir_all(out)?;
    let router = DualEncoderRouter::new(model, vocab.clone(), cfg.region_threshold)?;
    let eval = evaluate(&router, cfg, &mut rng)?;
    varmap.save(out.join("router.safetensors"))?;
    vocab.save(&out.join("vocab.json"))?;
    let meta = RouterMeta {
        format: ROUTER_FORMAT,
        model: model_cfg,
        vocab_fingerprint: vocab.fingerprint(),
        region_threshold: cfg.region_threshold,
        eval: serde_json::to_value(&eval)?,
        recipe: None,
    };
    std::fs::write(out.join("router.json"), serde_json::to_string_pretty(&meta)?)?;
    Ok(eval)
}

/// Retrieval quality on held-out frames: new routes in the unseen style's cities.
pub fn evaluate(
    router: &DualEncoderRouter,
    cfg: &TrainConfig,
    rng: &mut ChaCha8Rng,
) -> Result<RouterEval, Box<dyn std::error::Error>> {
    use dreamfly_cloud::memory::router::Router;
    let model_cfg = router.model().cfg.clone();
    let (cities, eps) = episodes(Style::SmallCity, &[100, 101], cfg.eval_routes_per_env, 202);
    let frames = frames_for(&cities, &eps, cfg, &model_cfg);
    let size = model_cfg.image_size as u32;
    let mut phrase = Scores::default();
    let mut whole = Scores::default();
    for f in &frames {
        for (&(env, id), share) in &f.shares {
            let Some(l) = cities[env].landmark_by_instance(id) else { continue };
            let instr = router.encode_instruction(&describe_landmark(l, rng))?;
            phrase.add(&router.route(&f.rgb, size, size, &instr)?.relevance, share);
        }
    }
    // Each route's whole instruction, encoded once, and its goal landmark.
    let queries: Vec<Option<(dreamfly_cloud::memory::router::EncodedInstruction, u32)>> = eps
        .iter()
        .map(|e| {
            let env = cities.iter().position(|c| splits::env_name(&c.spec) == e.env)?;
            let goal = cities[env].nearest_landmark(e.goal())?;
            Some(router.encode_instruction(&e.instruction).map(|i| (i, goal.instance)))
        })
        .map(Option::transpose)
        .collect::<Result<_, _>>()?;
    for f in &frames {
        let Some((instr, goal)) = &queries[f.episode] else { continue };
        if let Some(share) = f.shares.get(&(f.env, *goal)) {
            whole.add(&router.route(&f.rgb, size, size, instr)?.relevance, share);
        }
    }
    Ok(RouterEval {
        frames: frames.len(),
        queries: phrase.queries,
        auc: auc(&mut phrase.scored),
        top1: phrase.hits as f64 / phrase.queries.max(1) as f64,
        instruction_queries: whole.queries,
        instruction_auc: auc(&mut whole.scored),
        instruction_top1: whole.hits as f64 / whole.queries.max(1) as f64,
    })
}

/// Cell scores against labels, pooled over queries.
#[derive(Default)]
struct Scores {
    scored: Vec<(f32, bool)>,
    queries: usize,
    hits: usize,
}

impl Scores {
    fn add(&mut self, relevance: &[f32], share: &[f32]) {
        let best = (0..relevance.len()).max_by(|a, b| relevance[*a].total_cmp(&relevance[*b])).unwrap_or(0);
        self.queries += 1;
        self.hits += (share[best] >= POSITIVE_SHARE) as usize;
        for (c, &r) in relevance.iter().enumerate() {
            if share[c] >= POSITIVE_SHARE {
                self.scored.push((r, true));
            } else if share[c] == 0.0 {
                self.scored.push((r, false));
            }
        }
    }
}

/// ROC AUC by ranks (ties count half).
pub fn auc(scored: &mut [(f32, bool)]) -> f64 {
    scored.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (mut pos, mut neg, mut rank_sum) = (0f64, 0f64, 0f64);
    let mut i = 0;
    while i < scored.len() {
        let mut j = i;
        while j < scored.len() && scored[j].0 == scored[i].0 {
            j += 1;
        }
        let avg_rank = (i + j + 1) as f64 / 2.0; // 1-based mean rank of the tie group
        for s in &scored[i..j] {
            if s.1 {
                pos += 1.0;
                rank_sum += avg_rank;
            } else {
                neg += 1.0;
            }
        }
        i = j;
    }
    if pos == 0.0 || neg == 0.0 {
        return 0.5;
    }
    (rank_sum - pos * (pos + 1.0) / 2.0) / (pos * neg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use dreamfly_cloud::memory::router::RouterError;

    #[test]
    fn auc_hand_computed() {
        let mut s = vec![(0.9, true), (0.8, false), (0.7, true), (0.1, false)];
        assert!((auc(&mut s) - 0.75).abs() < 1e-12);
        let mut ties = vec![(0.5, true), (0.5, false)];
        assert!((auc(&mut ties) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn tiny_training_runs_saves_and_loads() {
        let dir = tempfile::tempdir().unwrap();
        let mut losses = Vec::new();
        let eval = train(&TrainConfig::tiny_preset(), dir.path(), &mut |p| losses.push(p.loss)).unwrap();
        assert_eq!(losses.len(), 12);
        assert!(losses.iter().all(|l| l.is_finite()));
        assert!(eval.queries > 0 && (0.0..=1.0).contains(&eval.auc));
        let r = DualEncoderRouter::load(dir.path()).unwrap();
        use dreamfly_cloud::memory::router::Router;
        let instr = r.encode_instruction("fly to the red dome").unwrap();
        let out = r.route(&vec![128u8; 128 * 128 * 3], 128, 128, &instr).unwrap();
        assert_eq!((out.features.len(), out.relevance.len()), (64 * 64, 64));
        // Wrong size, empty instruction, corrupt checkpoint: clear errors.
        assert!(matches!(r.route(&vec![0u8; 64 * 64 * 3], 64, 64, &instr), Err(RouterError::WrongSize { .. })));
        assert!(matches!(r.encode_instruction("  ,. "), Err(RouterError::EmptyInstruction)));
        std::fs::write(dir.path().join("router.safetensors"), b"garbage").unwrap();
        let msg = DualEncoderRouter::load(dir.path()).err().unwrap().to_string();
        assert!(msg.contains("router.safetensors"), "{msg}");
    }
}
