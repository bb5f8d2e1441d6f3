//! Whole expert routes as a training objective: a route is laid out as the reader's layout of
//! its last decision without the frame and the slots, [BOS] w_0 … w_{n−1} [ASSIST] a_0 … a_{T−2},
//! the text read bidirectionally and the actions causally ([`attends`]), and every a_t is
//! supervised in one pass at the token before it: the position that predicts slot 0 when the
//! policy is at step t. The reader ([`super::reader`]) trains on it alone; the policy
//! rehearses it beside L_act (`--rehearse`); [`reader_fit`] scores held-out routes with it.

use super::text::TrainingText;
use candle_core::{Device, Tensor};
use dreamfly_cloud::policy::features::{mark_tensors, text_tensor};
use dreamfly_cloud::policy::model::{Config, DreamFlyPolicy, Marks};
use dreamfly_cloud::policy::tokens::{Layout, attends, pad_rows};
use dreamfly_proto::Action;
use dreamfly_sim::dataset::Episode;
use std::sync::Arc;

/// One expert route as the reader learns it: the instruction's tokens, each one's clause, the
/// text encoder's features of them (encoder path), and every action.
#[derive(Debug, Clone, PartialEq)]
pub struct Route {
    pub words: Vec<u32>,
    pub clauses: Vec<u32>,
    pub text: Option<Arc<[f32]>>,
    pub actions: Vec<Action>,
}

impl Route {
    /// The routes of `episodes` (named `source` in errors), tokenised; an instruction longer
    /// than `max_text` or a route without actions is refused, not cut.
    pub fn from_episodes(
        episodes: &[Episode],
        text: &TrainingText,
        cfg: &Config,
        source: &str,
    ) -> Result<Vec<Route>, String> {
        text.prepare(episodes.iter().map(|e| e.instruction.as_str())).map_err(|e| format!("{source}: {e:#}"))?;
        episodes
            .iter()
            .enumerate()
            .map(|(i, e)| {
                let read = text.read(&e.instruction).map_err(|r| format!("{source}, episode {i}: {r}"))?;
                let words = read.ids.clone();
                if words.len() > cfg.max_text {
                    return Err(format!(
                        "{source}, episode {i} ({}): instruction of {} tokens exceeds max_text {}",
                        e.image_path,
                        words.len(),
                        cfg.max_text
                    ));
                }
                if e.actions.is_empty() {
                    return Err(format!("{source}, episode {i} ({}): no actions", e.image_path));
                }
                Ok(Route {
                    words,
                    clauses: read.clauses.clone(),
                    text: read.features.clone(),
                    actions: e.actions.clone(),
                })
            })
            .collect()
    }

    /// The actions taught: the policy reads at most `history` executed actions, so no decision
    /// after that many is.
    pub fn taught(&self, cfg: &Config) -> &[Action] {
        &self.actions[..self.actions.len().min(cfg.history + 1)]
    }
}

/// A batch of routes as tensors: ids, marks and position ids (b, L), key mask (b, L),
/// structure (b, 1, L, L), the flat read indices (n) and their targets χ(a_t) (n).
struct RouteBatch {
    ids: Tensor,
    marks: Marks,
    text: Option<Tensor>,
    positions: Tensor,
    key_mask: Tensor,
    structure: Tensor,
    reads: Tensor,
    targets: Tensor,
}

fn route_batch(cfg: &Config, routes: &[&Route], dev: &Device) -> candle_core::Result<RouteBatch> {
    let vocab = cfg.vocab();
    let mut rows = Vec::with_capacity(routes.len());
    let mut layouts = Vec::with_capacity(routes.len());
    let mut targets = Vec::new();
    for r in routes {
        let taught = r.taught(cfg);
        let executed = taught.len() - 1;
        // Token-part indices: the frame is absent, so the layout starts at [BOS].
        let l = Layout { image_tokens: 0, text_tokens: r.words.len(), executed, k: 0 };
        let context: Vec<u32> =
            r.words.iter().copied().chain(taught[..executed].iter().map(|&a| vocab.action(a))).collect();
        rows.push(l.tokens(&vocab, &context, &[]));
        layouts.push(l);
        targets.extend(taught.iter().map(|&a| vocab.action(a)));
    }
    let (ids, mask, width) = pad_rows(&rows, 0);
    let b = rows.len();
    let reads: Vec<u32> = layouts
        .iter()
        .enumerate()
        .flat_map(|(i, l)| (0..=l.executed).map(move |t| (i * width + l.assist() + t) as u32))
        .collect();
    // The policy's ids in sequence order: the frame holds 0..P, [BOS] is at P.
    let p = cfg.image_tokens();
    let positions: Vec<u32> =
        layouts.iter().flat_map(|l| (0..width).map(move |i| if i < l.len() { (p + i) as u32 } else { 0 })).collect();
    let mut structure = vec![0f32; b * width * width];
    for (i, l) in layouts.iter().enumerate() {
        for q in 0..l.len() {
            for k in (0..l.len()).filter(|&k| !attends(l, q, k)) {
                structure[(i * width + q) * width + k] = -1e9;
            }
        }
    }
    let n = targets.len();
    Ok(RouteBatch {
        marks: mark_tensors(
            cfg,
            &layouts,
            &rows,
            &routes.iter().map(|r| r.clauses.as_slice()).collect::<Vec<_>>(),
            width,
            dev,
        )?,
        text: text_tensor(cfg, &layouts, &routes.iter().map(|r| r.text.as_deref()).collect::<Vec<_>>(), width, dev)?,
        ids: Tensor::from_vec(ids, (b, width), dev)?,
        positions: Tensor::from_vec(positions, (b, width), dev)?,
        key_mask: Tensor::from_vec(mask, (b, width), dev)?,
        structure: Tensor::from_vec(structure, (b, 1, width, width), dev)?,
        reads: Tensor::from_vec(reads, n, dev)?,
        targets: Tensor::from_vec(targets, n, dev)?,
    })
}

/// Routes a model of `cfg` can learn from: some, none empty, every instruction within max_text.
pub fn check_routes(cfg: &Config, routes: &[Route]) -> Result<(), String> {
    if routes.is_empty() {
        return Err("no training routes".into());
    }
    match routes.iter().position(|r| r.words.len() > cfg.max_text || r.actions.is_empty()) {
        Some(i) => Err(format!("route {i}: no actions, or an instruction beyond max_text")),
        None => Ok(()),
    }
}

/// The reader's loss on `routes`: the mean cross-entropy of every taught action.
pub fn route_loss(model: &DreamFlyPolicy, routes: &[&Route]) -> candle_core::Result<Tensor> {
    let x = route_batch(&model.cfg, routes, &Device::Cpu)?;
    let logits =
        model.forward_routes(&x.ids, &x.marks, x.text.as_ref(), &x.positions, &x.key_mask, &x.structure, &x.reads)?;
    candle_nn::loss::cross_entropy(&logits, &x.targets)
}

/// How the reader reads held-out routes, teacher-forced: every taught decision's next action.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReaderFit {
    pub decisions: usize,
    /// Mean cross-entropy (nats) over the full vocabulary.
    pub nll: f64,
    /// Share whose arg-max over χ(A) (what the sampler draws from) is the expert's action.
    pub accuracy: f64,
    /// The same for the first decision of a route alone.
    pub first_accuracy: f64,
}

pub fn reader_fit(model: &DreamFlyPolicy, routes: &[Route]) -> candle_core::Result<ReaderFit> {
    let cfg = &model.cfg;
    let dev = Device::Cpu;
    let actions = cfg.vocab().action_range();
    let (mut nll, mut right, mut first_right, mut n) = (0.0f64, 0usize, 0usize, 0usize);
    for chunk in routes.chunks(32) {
        let picked: Vec<&Route> = chunk.iter().collect();
        let x = route_batch(cfg, &picked, &dev)?;
        let logits = model.forward_routes(
            &x.ids,
            &x.marks,
            x.text.as_ref(),
            &x.positions,
            &x.key_mask,
            &x.structure,
            &x.reads,
        )?;
        let logp = candle_nn::ops::log_softmax(&logits, candle_core::D::Minus1)?;
        let picked_logp = logp.gather(&x.targets.unsqueeze(1)?, 1)?.squeeze(1)?.to_vec1::<f32>()?;
        let best = logits.narrow(1, actions.start, Action::COUNT)?.argmax(1)?.to_vec1::<u32>()?;
        let targets = x.targets.to_vec1::<u32>()?;
        let mut at = 0;
        for r in chunk {
            for i in at..at + r.taught(cfg).len() {
                let ok = best[i] as usize + actions.start == targets[i] as usize;
                right += ok as usize;
                first_right += (ok && i == at) as usize;
                nll -= picked_logp[i] as f64;
            }
            at += r.taught(cfg).len();
        }
        n += targets.len();
    }
    let per = |x: f64, d: usize| if d == 0 { f64::NAN } else { x / d as f64 };
    Ok(ReaderFit {
        decisions: n,
        nll: per(nll, n),
        accuracy: per(right as f64, n),
        first_accuracy: per(first_right as f64, routes.len()),
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use dreamfly_cloud::policy::features::{context_words, tokens};

    /// A tiny reader: 3 actions of history, 6 words of text.
    pub(crate) fn reader_cfg() -> Config {
        Config { history: 3, max_text: 6, ..Config::tiny(12) }
    }

    #[test]
    fn a_route_row_is_the_policy_row_of_its_last_decision_without_frame_and_slots() {
        let cfg = reader_cfg();
        let v = cfg.vocab();
        let route = Route {
            words: vec![4, 5],
            clauses: vec![1, 2],
            text: None,
            actions: vec![Action::Up, Action::TurnLeft, Action::Stop],
        };
        let x = route_batch(&cfg, &[&route], &Device::Cpu).unwrap();
        let row = x.ids.to_vec2::<u32>().unwrap().remove(0);
        let (up, left) = (v.action(Action::Up), v.action(Action::TurnLeft));
        assert_eq!(row, vec![v.bos(), 4, 5, v.assist(), up, left]);
        // The policy at t = 2 reads the same tokens, at the same ids, after its frame.
        let context = context_words(&cfg, &route.words, &route.clauses, &route.actions[..2]).unwrap();
        let policy = tokens(&cfg, &[&context], &[vec![None; cfg.k]], &Device::Cpu).unwrap();
        let p = cfg.image_tokens();
        let policy_ids = policy.ids.to_vec2::<u32>().unwrap().remove(0);
        assert_eq!(&policy_ids[..row.len()], &row[..]);
        let policy_positions = policy.positions.to_vec2::<u32>().unwrap().remove(0);
        assert_eq!(x.positions.to_vec2::<u32>().unwrap()[0], policy_positions[p..p + row.len()]);
        // a_0 at [ASSIST] (3), a_1 at e_0 (4), a_2 = Stop at e_1 (5), the policy's slot-0 read.
        assert_eq!(x.reads.to_vec1::<u32>().unwrap(), vec![3, 4, 5]);
        let q0 = policy.queries.to_vec1::<u32>().unwrap()[0] as usize;
        assert_eq!(q0, p + 5);
        assert_eq!(x.targets.to_vec1::<u32>().unwrap(), vec![up, left, v.action(Action::Stop)]);
        // The words never see the actions; e_0 sees the words and itself, not e_1.
        let s = x.structure.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let open = |q: usize, k: usize| s[q * 6 + k] == 0.0;
        assert!(open(1, 3) && !open(1, 4), "a word sees [ASSIST], not e_0");
        assert!(open(4, 2) && open(4, 4) && !open(4, 5));
        // The same marks as the policy's row.
        let (route_marks, policy_marks) = (x.marks, policy.marks);
        let pick = |m: &Marks| [&m.place, &m.leg, &m.clause].map(|t| t.to_vec2::<u32>().unwrap().remove(0));
        let (a, b) = (pick(&route_marks), pick(&policy_marks));
        for (r, p) in a.iter().zip(&b) {
            assert_eq!(r[..], p[..row.len()]);
        }
        assert_eq!(a[2], vec![0, 1, 2, 0, 0, 0], "the words' clauses");
        assert_eq!((a[0][4..].to_vec(), a[1][4..].to_vec()), (vec![1, 1], vec![1, 2]), "Up, then TurnLeft");
    }

    #[test]
    fn decisions_past_the_history_are_not_taught_and_padding_is_masked() {
        let cfg = reader_cfg();
        let long = Route { words: vec![4], clauses: vec![1], text: None, actions: vec![Action::Up; 6] };
        let short = Route { words: vec![4, 5, 6], clauses: vec![1, 1, 1], text: None, actions: vec![Action::Stop] };
        let x = route_batch(&cfg, &[&long, &short], &Device::Cpu).unwrap();
        // history 3: a_0 … a_3 taught, read at [ASSIST] (2) and e_0 … e_2 (3–5).
        let (b, width) = x.ids.dims2().unwrap();
        assert_eq!((b, width), (2, 6));
        assert_eq!(x.reads.to_vec1::<u32>().unwrap(), vec![2, 3, 4, 5, 6 + 4]);
        assert_eq!(x.key_mask.to_vec2::<f32>().unwrap()[1], vec![1., 1., 1., 1., 1., 0.]);
    }
}
