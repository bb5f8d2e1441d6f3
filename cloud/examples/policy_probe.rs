//! What a trained policy predicts on its own training data: the arg-max of slot 0 over 512
//! cached decisions, its accuracy against the expert, and the share of the most common
//! expert action (a policy that only learned the prior scores about that).
//!
//! `cargo run --release -p dreamfly-cloud --example policy_probe -- models/policy`
//! (needs `data/cache/policy-train.*` from `dreamfly train policy`).

use candle_core::Device;
use dreamfly_cloud::policy::checkpoint::load_policy;
use dreamfly_cloud::policy::data::StepCache;
use dreamfly_cloud::policy::features::{Context, context_words, inputs, tokens};
use dreamfly_cloud::text::Vocab;
use dreamfly_proto::Action;
use std::path::Path;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::env::args().nth(1).unwrap_or_else(|| "models/policy".into());
    let vocab = Vocab::load(Path::new("models/router/vocab.json"))?;
    let (model, meta) = load_policy(Path::new(&dir), vocab.fingerprint())?;
    let cache = StepCache::load(Path::new("data/cache/policy-train"), &meta.data_key)?
        .ok_or("no training cache for this checkpoint's data: run `dreamfly train policy` first")?;
    let cfg = &model.cfg;
    let dev = Device::Cpu;
    let range = cfg.vocab().action_range();
    let (mut predicted, mut expert) = ([0usize; Action::COUNT], [0usize; Action::COUNT]);
    let mut correct = 0;
    let idx: Vec<usize> = (0..512).map(|i| i * 4441 % cache.len()).collect();
    for chunk in idx.chunks(32) {
        let (mut rows, mut words, mut steps, mut targets) = (vec![], vec![], vec![], vec![]);
        for &i in chunk {
            let (ep, t, r) = cache.step(i);
            rows.push(r);
            words.push(context_words(cfg, &ep.words, &ep.clauses, &ep.actions[..t])?);
            steps.push(t);
            targets.push(ep.expert_action(t).id() as usize);
        }
        let x = inputs(cfg, &rows, &dev)?;
        let words: Vec<&Context> = words.iter().collect();
        let tk = tokens(cfg, &words, &steps, &vec![vec![None; cfg.k]; chunk.len()], &dev)?;
        let logits = model.forward(&model.encode_context(&x)?, &tk)?;
        for (slots, &want) in logits.narrow(2, range.start, Action::COUNT)?.to_vec3::<f32>()?.iter().zip(&targets) {
            let best = (0..Action::COUNT).max_by(|&a, &b| slots[0][a].total_cmp(&slots[0][b])).unwrap_or(0);
            predicted[best] += 1;
            expert[want] += 1;
            correct += (best == want) as usize;
        }
    }
    let n = idx.len() as f64;
    println!("arg-max of slot 0 by action id: {predicted:?}");
    println!("expert actions by id:           {expert:?}");
    println!(
        "accuracy {:.3}; the most common expert action alone would score {:.3}",
        correct as f64 / n,
        *expert.iter().max().unwrap_or(&0) as f64 / n
    );
    Ok(())
}
