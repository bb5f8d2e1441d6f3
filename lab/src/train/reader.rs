//! `dreamfly lab train reader`: the policy's text path pretrained on whole expert routes, the
//! step Dream takes when it starts its diffusion model from an autoregressive model's weights.
//!
//! The objective is [`super::routes`]'s: one step of 32 routes supervises about 1160 decisions
//! where a policy step supervises 32, and a reader of this size begins to read only after about 1.5 M of them (lab/tools/text_probe.py, docs/results.md).
//! The checkpoint is a whole policy, its frame and memory weights as initialised (the adapter
//! the identity), for `lab train policy --init`.

use super::policy::{PolicyTrainConfig, Progress, Start, TrainError, optimise, prepare};
use super::routes::{Route, check_routes, route_loss};
use dreamfly_cloud::policy::checkpoint::PolicyMeta;
use dreamfly_cloud::policy::model::Config;
use std::path::Path;

/// Trains (or resumes) a reader of `model_cfg` into `out` on `routes`; `data_key` names the
/// route files.
#[allow(clippy::too_many_arguments)]
pub fn train_reader(
    model_cfg: &Config,
    tc: &PolicyTrainConfig,
    routes: &[Route],
    vocab_fingerprint: u64,
    data_key: &str,
    out: &Path,
    start: &Start,
    progress: &mut dyn FnMut(Progress),
) -> Result<PolicyMeta, TrainError> {
    model_cfg.validate().map_err(TrainError::Invalid)?;
    if tc.batch == 0 {
        return Err(TrainError::Invalid("batch 0".into()));
    }
    check_routes(model_cfg, routes).map_err(TrainError::Invalid)?;
    let (varmap, model, mut meta) = prepare(model_cfg, tc, vocab_fingerprint, data_key, out, start)?;
    let lengths: Vec<usize> = routes.iter().map(|r| r.words.len() + r.taught(model_cfg).len()).collect();
    optimise(&varmap, &mut meta, tc, &lengths, out, progress, &mut |_, idx| {
        route_loss(&model, &idx.iter().map(|&i| &routes[i]).collect::<Vec<_>>())
    })?;
    Ok(meta)
}

#[cfg(test)]
mod tests {
    use super::super::routes::reader_fit;
    use super::super::routes::tests::reader_cfg;
    use super::*;
    use candle_core::{Device, Tensor};
    use dreamfly_cloud::policy::model::MemoryReading;
    use dreamfly_proto::Action;

    #[test]
    fn the_reader_learns_a_route_and_its_checkpoint_starts_a_policy() {
        let cfg = reader_cfg();
        let routes = vec![
            Route {
                words: vec![4, 5],
                clauses: vec![1, 1],
                text: None,
                actions: vec![Action::Up, Action::TurnLeft, Action::Stop],
            },
            Route { words: vec![6], clauses: vec![1], text: None, actions: vec![Action::Forward9, Action::Stop] },
        ];
        let tc =
            PolicyTrainConfig { steps: 150, batch: 2, warmup: 5, length_window: 0, ..PolicyTrainConfig::tiny_preset() };
        let dir = tempfile::tempdir().unwrap();
        let meta = train_reader(&cfg, &tc, &routes, 1, "routes", dir.path(), &Start::Fresh, &mut |_| {}).unwrap();
        let (first, last) = (meta.losses[0].1, meta.losses.last().unwrap().1);
        assert!(last < 0.3 * first, "the reader fits two routes: {first} → {last}");
        let (model, _) = dreamfly_cloud::policy::checkpoint::load_policy(dir.path(), 1).unwrap();
        let fit = reader_fit(&model, &routes).unwrap();
        assert_eq!(fit.decisions, 5);
        assert_eq!((fit.accuracy, fit.first_accuracy), (1.0, 1.0), "{fit:?}");
        // Uniform over the vocabulary would be ln |V| ≈ 3.3 nats.
        assert!(fit.nll < 0.5, "{fit:?}");
        // A policy of the same config starts from it (the --init check) …
        let (_, _, started) =
            prepare(&cfg, &tc, 1, "steps", &dir.path().join("policy"), &Start::From(dir.path().to_path_buf())).unwrap();
        assert_eq!(started.parent.map(|p| p.data_key), Some("routes".to_string()));
        // … so do the ablations (K = 1, no memory), with the reader's weights where they share them.
        let ablation = Config { k: 1, memory: MemoryReading::None, ..cfg.clone() };
        let (vars, _, _) =
            prepare(&ablation, &tc, 1, "steps", &dir.path().join("w-o"), &Start::From(dir.path().to_path_buf()))
                .unwrap();
        let saved = candle_core::safetensors::load(dir.path().join("policy.safetensors"), &Device::Cpu).unwrap();
        let vars = vars.data().lock().unwrap();
        assert!(!vars.keys().any(|n| n.starts_with("memory.")));
        let rows = |t: &Tensor| t.to_vec2::<f32>().unwrap();
        assert_eq!(rows(&vars["lm_head.weight"]), rows(&saved["lm_head.weight"]));
        let positions = rows(&saved["positions.weight"]);
        assert_eq!(rows(&vars["positions.weight"]), positions[..ablation.max_len()], "the common position rows");
    }
}
