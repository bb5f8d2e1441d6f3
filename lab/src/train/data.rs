//! The policy's training data: every decision step of a split with its prefix memory.
//!
//! Built once from a dataset by running the frozen router and memory operator along the
//! expert trajectories ([`crate::train::prefix`], the deployment code path), then saved as one
//! safetensors file plus a JSON index, keyed by a hash of everything it was built from, so
//! every ablation and LiteStop trains on identical inputs.
//!
//! A cache can also hold *corrected* episodes (DAgger, [`crate::dagger`]): trajectories the
//! policy flew itself, whose memories are built from the frames it saw and whose context
//! holds the actions it executed, each step labelled with the expert's actions from the state
//! it reached. [`CachedEpisode::labels_at`] is the one place a step's supervision is read.

use crate::train::prefix::{RecordedFrame, prefix_memories};
use crate::train::text::TrainingText;
use candle_core::{Device, Tensor};
use dreamfly_cloud::memory::{MemoryConfig, Router};
use dreamfly_cloud::policy::features::{OwnedRows, Rows};
use dreamfly_cloud::policy::model::Config;
use dreamfly_cloud::text::{Vocab, clauses};
use dreamfly_proto::Action;
use dreamfly_sim::dataset::{Episode, FrameSource};
use dreamfly_sim::render::POLICY_RESOLUTION;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CachedEpisode {
    pub name: String,
    /// The instruction, which the text encoder path reads its features from
    /// ([`StepCache::read_text`]); empty in caches built before it was kept.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub instruction: String,
    /// The router vocabulary's word ids, or after [`StepCache::read_text`] the encoder's pieces.
    pub words: Vec<u32>,
    /// Each word's clause (`text::clauses`); empty in caches built before clause marks, which
    /// [`StepCache::fill_clauses`] completes.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub clauses: Vec<u32>,
    /// The executed decisions (the expert's own for an expert episode).
    pub actions: Vec<Action>,
    /// Per step, the expert's actions from the state reached (corrected episodes only;
    /// empty for an expert episode, whose own actions are its labels).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub labels: Vec<Vec<Action>>,
    /// Index of its first step in the cache.
    pub first: usize,
    /// The text encoder's features of `words` (encoder path; never saved: the text store has them).
    #[serde(skip)]
    pub text: Option<Arc<[f32]>>,
}

impl CachedEpisode {
    /// What supervises step t: a sequence and the offset of a*_t in it. The supervised
    /// horizon ends with the sequence (`loss::valid_prefix`): an expert route ends in Stop, a
    /// corrected label is the start of one.
    pub fn labels_at(&self, t: usize) -> (&[Action], usize) {
        match self.labels.get(t) {
            Some(l) => (l, 0),
            None => (&self.actions, t),
        }
    }

    /// a*_t, the expert's next action at step t.
    pub fn expert_action(&self, t: usize) -> Action {
        let (l, o) = self.labels_at(t);
        l.get(o).copied().unwrap_or(Action::Stop)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Index {
    key: String,
    side: usize,
    cell_width: usize,
    slots: usize,
    slot_width: usize,
    episodes: Vec<CachedEpisode>,
}

/// What a cache is built from.
#[derive(Clone, Copy)]
pub struct Sources<'a> {
    pub episodes: &'a [Episode],
    /// Per episode, per step, the expert's labels (corrected episodes); empty for expert data.
    pub labels: &'a [Vec<Vec<Action>>],
    pub frames: &'a FrameSource,
    pub router: &'a dyn Router,
    pub vocab: &'a Vocab,
    pub memory: &'a MemoryConfig,
}

pub struct StepCache {
    index: Index,
    pixels: Vec<u8>,
    cells: Vec<f32>,
    slots: Vec<f32>,
    valid: Vec<f32>,
    /// (episode, t) of each step.
    steps: Vec<(u32, u32)>,
}

#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error("episode {episode}: {reason}")]
    Episode { episode: String, reason: String },
    #[error("{file}: {reason}")]
    File { file: PathBuf, reason: String },
}

fn file_err(file: &Path, e: impl std::fmt::Display) -> CacheError {
    CacheError::File { file: file.to_path_buf(), reason: e.to_string() }
}

/// Corrected labels: none, or one non-empty sequence per step.
fn check_labels(labels: &[Vec<Action>], steps: usize) -> Result<(), String> {
    if labels.is_empty() {
        return Ok(());
    }
    if labels.len() != steps {
        return Err(format!("{} label sequences for {steps} steps", labels.len()));
    }
    match labels.iter().position(|l| l.is_empty()) {
        Some(t) => Err(format!("step {t} has no label")),
        None => Ok(()),
    }
}

impl StepCache {
    /// Renders (or reads) every frame, runs router + memory, and keeps the rows.
    pub fn build(
        key: &str,
        src: &Sources<'_>,
        cfg: &Config,
        tick: &(dyn Fn() + Sync),
    ) -> Result<StepCache, CacheError> {
        let Sources { episodes, labels, frames, router, vocab, memory } = *src;
        if !labels.is_empty() && labels.len() != episodes.len() {
            return Err(CacheError::Episode {
                episode: "(all)".into(),
                reason: format!("{} label lists for {} episodes", labels.len(), episodes.len()),
            });
        }
        let res = POLICY_RESOLUTION;
        let per: Vec<Result<Vec<OwnedRows>, CacheError>> = episodes
            .par_iter()
            .map(|e| {
                let err = |reason: String| CacheError::Episode { episode: e.image_path.clone(), reason };
                let rgb: Vec<Vec<u8>> = (0..e.actions.len())
                    .map(|i| frames.frame(e, i, res, res))
                    .collect::<Result<_, _>>()
                    .map_err(|x| err(x.to_string()))?;
                let recorded: Vec<RecordedFrame> =
                    rgb.iter().map(|p| RecordedFrame { rgb: p, width: res, height: res }).collect();
                let steps = prefix_memories(router, memory, &e.instruction, &recorded, cfg.router_dim)
                    .map_err(|x| err(x.to_string()))?;
                let rows = steps
                    .iter()
                    .zip(&rgb)
                    .map(|(s, px)| OwnedRows::build(cfg, px, res, res, &s.routed, &s.memory).map_err(&err))
                    .collect();
                tick();
                rows
            })
            .collect();
        let mut cache = StepCache {
            index: Index {
                key: key.to_string(),
                side: cfg.image_size,
                cell_width: cfg.image_tokens() * (cfg.router_dim + 1),
                slots: cfg.slots,
                slot_width: cfg.slot_width(),
                episodes: Vec::new(),
            },
            pixels: Vec::new(),
            cells: Vec::new(),
            slots: Vec::new(),
            valid: Vec::new(),
            steps: Vec::new(),
        };
        for (i, (e, rows)) in episodes.iter().zip(per).enumerate() {
            let rows = rows?;
            let labels = labels.get(i).cloned().unwrap_or_default();
            if let Err(reason) = check_labels(&labels, e.actions.len()) {
                return Err(CacheError::Episode { episode: e.image_path.clone(), reason });
            }
            let words = vocab.encode(&e.instruction);
            if words.len() > cfg.max_text {
                return Err(CacheError::Episode {
                    episode: e.image_path.clone(),
                    reason: format!("instruction of {} tokens exceeds max_text {}", words.len(), cfg.max_text),
                });
            }
            let ei = cache.index.episodes.len() as u32;
            cache.index.episodes.push(CachedEpisode {
                name: e.image_path.clone(),
                instruction: e.instruction.clone(),
                text: None,
                clauses: clauses(&e.instruction),
                words,
                actions: e.actions.clone(),
                labels,
                first: cache.steps.len(),
            });
            for (t, r) in rows.into_iter().enumerate() {
                cache.pixels.extend_from_slice(&r.pixels);
                cache.cells.extend_from_slice(&r.cells);
                cache.slots.extend_from_slice(&r.slots);
                cache.valid.extend_from_slice(&r.valid);
                cache.steps.push((ei, t as u32));
            }
        }
        Ok(cache)
    }

    pub fn key(&self) -> &str {
        &self.index.key
    }

    /// Whether some episode lacks its clauses (a cache built before they were kept).
    pub fn lacks_clauses(&self) -> bool {
        self.index.episodes.iter().any(|e| e.clauses.len() != e.words.len())
    }

    /// Sets each episode's clauses from `episodes`, the ones the cache was built from, in order.
    pub fn fill_clauses(&mut self, episodes: &[Episode]) -> Result<(), CacheError> {
        if episodes.len() != self.index.episodes.len() {
            return Err(CacheError::Episode {
                episode: "(all)".into(),
                reason: format!("{} episodes for a cache of {}", episodes.len(), self.index.episodes.len()),
            });
        }
        for (cached, e) in self.index.episodes.iter_mut().zip(episodes) {
            let clauses = clauses(&e.instruction);
            if cached.name != e.image_path || clauses.len() != cached.words.len() {
                return Err(CacheError::Episode {
                    episode: cached.name.clone(),
                    reason: format!("is not {} of the source, or its text has changed", e.image_path),
                });
            }
            cached.clauses = clauses;
        }
        Ok(())
    }

    /// Reads every episode's instruction as `text` does: on the text encoder's path the
    /// words, clauses and features become the encoder's (the vocabulary path keeps the cache's).
    pub fn read_text(&mut self, text: &TrainingText) -> Result<(), CacheError> {
        if matches!(text, TrainingText::Vocabulary(_)) {
            return Ok(());
        }
        let err = |e: &CachedEpisode, reason: String| CacheError::Episode { episode: e.name.clone(), reason };
        if let Some(e) = self.index.episodes.iter().find(|e| e.instruction.is_empty()) {
            return Err(err(e, "the cache was built before instructions were kept; delete it to rebuild".into()));
        }
        text.prepare(self.index.episodes.iter().map(|e| e.instruction.as_str()))
            .map_err(|x| CacheError::Episode { episode: "(all)".into(), reason: format!("{x:#}") })?;
        for e in &mut self.index.episodes {
            let read = text.read(&e.instruction).map_err(|r| err(e, r))?;
            e.words = read.ids.clone();
            e.clauses = read.clauses.clone();
            e.text = read.features.clone();
        }
        Ok(())
    }

    /// Appends another cache of the same row sizes; the key becomes `key` (it must name both).
    pub fn append(&mut self, other: StepCache, key: String) -> Result<(), CacheError> {
        let (a, b) = (&self.index, &other.index);
        if (a.side, a.cell_width, a.slots, a.slot_width) != (b.side, b.cell_width, b.slots, b.slot_width) {
            return Err(CacheError::File {
                file: PathBuf::from(&b.key),
                reason: "rows of another size than the cache it is appended to".into(),
            });
        }
        let (episodes, steps) = (self.index.episodes.len() as u32, self.steps.len());
        self.index.key = key;
        self.index
            .episodes
            .extend(other.index.episodes.into_iter().map(|e| CachedEpisode { first: e.first + steps, ..e }));
        self.steps.extend(other.steps.into_iter().map(|(e, t)| (e + episodes, t)));
        self.pixels.extend(other.pixels);
        self.cells.extend(other.cells);
        self.slots.extend(other.slots);
        self.valid.extend(other.valid);
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    pub fn episodes(&self) -> &[CachedEpisode] {
        &self.index.episodes
    }

    /// Step i: its episode, its t, and its rows.
    pub fn step(&self, i: usize) -> (&CachedEpisode, usize, Rows<'_>) {
        let (e, t) = self.steps[i];
        let ix = &self.index;
        let px = ix.side * ix.side * 3;
        let rows = Rows {
            pixels: &self.pixels[i * px..(i + 1) * px],
            cells: &self.cells[i * ix.cell_width..(i + 1) * ix.cell_width],
            slots: &self.slots[i * ix.slots * ix.slot_width..(i + 1) * ix.slots * ix.slot_width],
            valid: &self.valid[i * ix.slots..(i + 1) * ix.slots],
        };
        (&ix.episodes[e as usize], t as usize, rows)
    }

    /// Checks the cache was built for this model's input sizes.
    pub fn check(&self, cfg: &Config) -> Result<(), String> {
        let ix = &self.index;
        if ix.side != cfg.image_size
            || ix.cell_width != cfg.image_tokens() * (cfg.router_dim + 1)
            || ix.slots != cfg.slots
            || ix.slot_width != cfg.slot_width()
        {
            return Err(format!(
                "cache rows (frame {}, cells {}, {} slots × {}) do not fit the policy config",
                ix.side, ix.cell_width, ix.slots, ix.slot_width
            ));
        }
        Ok(())
    }

    /// `<stem>.safetensors` with the rows and `<stem>.json` with the index.
    pub fn save(&self, stem: &Path) -> Result<(), CacheError> {
        let dev = Device::Cpu;
        let n = self.steps.len();
        let flat_steps: Vec<u32> = self.steps.iter().flat_map(|&(e, t)| [e, t]).collect();
        let t = |r: candle_core::Result<Tensor>| r.map_err(|e| file_err(stem, e));
        let tensors: HashMap<String, Tensor> = [
            ("pixels", t(Tensor::from_slice(&self.pixels, self.pixels.len(), &dev))?),
            ("cells", t(Tensor::from_slice(&self.cells, self.cells.len(), &dev))?),
            ("slots", t(Tensor::from_slice(&self.slots, self.slots.len(), &dev))?),
            ("valid", t(Tensor::from_slice(&self.valid, self.valid.len(), &dev))?),
            ("steps", t(Tensor::from_slice(&flat_steps, 2 * n, &dev))?),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        if let Some(dir) = stem.parent() {
            std::fs::create_dir_all(dir).map_err(|e| file_err(dir, e))?;
        }
        let st = stem.with_extension("safetensors");
        candle_core::safetensors::save(&tensors, &st).map_err(|e| file_err(&st, e))?;
        self.save_index(stem)
    }

    /// `<stem>.json` alone (the rows unchanged), written whole or not at all: a reader that
    /// loads it meanwhile sees the old index or the new one.
    pub fn save_index(&self, stem: &Path) -> Result<(), CacheError> {
        let js = stem.with_extension("json");
        let part = stem.with_extension("json.part");
        let text = serde_json::to_string(&self.index).map_err(|e| file_err(&js, e))?;
        std::fs::write(&part, text).map_err(|e| file_err(&part, e))?;
        std::fs::rename(&part, &js).map_err(|e| file_err(&js, e))
    }

    /// Loads a saved cache; `None` when absent or built from different inputs (`key`).
    pub fn load(stem: &Path, key: &str) -> Result<Option<StepCache>, CacheError> {
        let js = stem.with_extension("json");
        let st = stem.with_extension("safetensors");
        let Ok(text) = std::fs::read_to_string(&js) else { return Ok(None) };
        let index: Index = serde_json::from_str(&text).map_err(|e| file_err(&js, e))?;
        if index.key != key {
            return Ok(None);
        }
        let mut tensors = candle_core::safetensors::load(&st, &Device::Cpu).map_err(|e| file_err(&st, e))?;
        let mut take = |name: &str| tensors.remove(name).ok_or_else(|| file_err(&st, format!("no tensor {name}")));
        let (px, cells, slots, valid, steps) =
            (take("pixels")?, take("cells")?, take("slots")?, take("valid")?, take("steps")?);
        let v = |r: candle_core::Result<Vec<f32>>| r.map_err(|e| file_err(&st, e));
        let flat: Vec<u32> = steps.to_vec1().map_err(|e| file_err(&st, e))?;
        let cache = StepCache {
            pixels: px.to_vec1().map_err(|e| file_err(&st, e))?,
            cells: v(cells.to_vec1())?,
            slots: v(slots.to_vec1())?,
            valid: v(valid.to_vec1())?,
            steps: flat.chunks_exact(2).map(|c| (c[0], c[1])).collect(),
            index,
        };
        let n = cache.steps.len();
        let ix = &cache.index;
        let sizes_ok = cache.pixels.len() == n * ix.side * ix.side * 3
            && cache.cells.len() == n * ix.cell_width
            && cache.slots.len() == n * ix.slots * ix.slot_width
            && cache.valid.len() == n * ix.slots
            && cache
                .steps
                .iter()
                .all(|&(e, t)| ix.episodes.get(e as usize).is_some_and(|ep| (t as usize) < ep.actions.len()))
            && ix.episodes.iter().all(|ep| check_labels(&ep.labels, ep.actions.len()).is_ok());
        if !sizes_ok {
            return Err(file_err(&st, "tensor sizes do not match the index (truncated or foreign file)"));
        }
        Ok(Some(cache))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use Action::*;

    /// A cache of one episode with `n` steps of 1-pixel-wide rows whose values are `fill`.
    fn cache(name: &str, actions: Vec<Action>, labels: Vec<Vec<Action>>, fill: f32) -> StepCache {
        let n = actions.len();
        let index = Index {
            key: name.into(),
            side: 1,
            cell_width: 2,
            slots: 1,
            slot_width: 1,
            episodes: vec![CachedEpisode {
                name: name.into(),
                instruction: String::new(),
                text: None,
                words: vec![1],
                clauses: vec![1],
                actions,
                labels,
                first: 0,
            }],
        };
        StepCache {
            index,
            pixels: vec![fill as u8; 3 * n],
            cells: vec![fill; 2 * n],
            slots: vec![fill; n],
            valid: vec![1.0; n],
            steps: (0..n as u32).map(|t| (0, t)).collect(),
        }
    }

    #[test]
    fn expert_steps_are_labelled_by_their_route_and_corrected_ones_by_their_labels() {
        let expert = cache("e", vec![Forward9, TurnLeft, Stop], vec![], 1.0);
        let ep = &expert.episodes()[0];
        assert_eq!(ep.labels_at(1), (&[Forward9, TurnLeft, Stop][..], 1));
        assert_eq!(ep.expert_action(2), Stop);
        // The policy turned right twice; the expert would have gone back left each time.
        let labels = vec![vec![Forward9, Stop], vec![TurnLeft, Forward9, Stop]];
        let corrected = cache("c", vec![TurnRight, TurnRight], labels, 2.0);
        let ep = &corrected.episodes()[0];
        assert_eq!(ep.labels_at(1), (&[TurnLeft, Forward9, Stop][..], 0));
        assert_eq!(ep.expert_action(0), Forward9);
    }

    #[test]
    fn appending_keeps_each_steps_rows_and_episode() {
        let mut all = cache("e", vec![Forward9, Stop], vec![], 1.0);
        let more = cache("c", vec![TurnRight, Stop], vec![vec![TurnLeft], vec![Stop]], 2.0);
        all.append(more, "e+c".into()).unwrap();
        assert_eq!((all.len(), all.key(), all.episodes().len()), (4, "e+c", 2));
        let (ep, t, rows) = all.step(3);
        assert_eq!((ep.name.as_str(), ep.first, t, rows.cells), ("c", 2, 1, &[2.0, 2.0][..]));
        assert_eq!(ep.expert_action(t), Stop);
        assert_eq!(all.step(1).2.cells, &[1.0, 1.0]);
        // Rows of another size do not mix.
        let mut other = cache("x", vec![Stop], vec![], 0.0);
        other.index.cell_width = 3;
        other.cells = vec![0.0; 3];
        assert!(all.append(other, "bad".into()).is_err());
    }

    #[test]
    fn a_saved_cache_with_a_step_missing_its_label_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let stem = dir.path().join("c");
        let good = cache("c", vec![TurnRight, Stop], vec![vec![TurnLeft], vec![Stop]], 2.0);
        good.save(&stem).unwrap();
        let back = StepCache::load(&stem, "c").unwrap().expect("same key");
        assert_eq!(back.episodes(), good.episodes());
        let bad = cache("c", vec![TurnRight, Stop], vec![vec![TurnLeft], vec![]], 2.0);
        bad.save(&stem).unwrap();
        assert!(StepCache::load(&stem, "c").is_err());
        assert_eq!(check_labels(&[vec![Stop]], 2), Err("1 label sequences for 2 steps".into()));
    }

    #[test]
    fn clauses_filled_into_an_old_cache_are_kept_by_saving_its_index() {
        let dir = tempfile::tempdir().unwrap();
        let stem = dir.path().join("c");
        let mut old = cache("c", vec![Forward9, Stop], vec![], 1.0);
        old.index.episodes[0].clauses.clear();
        old.save(&stem).unwrap();
        let mut back = StepCache::load(&stem, "c").unwrap().expect("same key");
        assert!(back.lacks_clauses());
        let source = Episode {
            env: "env".into(),
            image_path: "c".into(),
            instruction: "Up.".into(), // one word, as the cached words
            altitude: None,
            distance: None,
            actions: vec![Forward9, Stop],
            poses: vec![],
            frames: vec![],
        };
        let wrong = Episode { image_path: "other".into(), ..source.clone() };
        assert!(back.fill_clauses(std::slice::from_ref(&wrong)).is_err());
        back.fill_clauses(std::slice::from_ref(&source)).unwrap();
        back.save_index(&stem).unwrap();
        let again = StepCache::load(&stem, "c").unwrap().expect("same key");
        assert!(!again.lacks_clauses());
        assert_eq!(again.episodes()[0].clauses, vec![1]);
        assert!(!stem.with_extension("json.part").exists(), "the partial index was renamed into place");
    }
}
