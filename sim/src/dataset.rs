//! OpenFly-format datasets: annotation records, the loader (ours and real OpenFly data), the
//! paper's §4.1.1 clean-up, and frames rendered on demand or read from PNG files.
//!
//! A dataset folder holds `<split>.json` (a list of OpenFly records: `image_path`,
//! `gpt_instruction`, `action`, `index_list`, `pos`, `yaw`) and, for simulator data,
//! `envs.json` mapping each environment name (the first component of `image_path`) to its
//! [`CitySpec`], so any frame can be re-rendered. Frames on disk follow OpenFly's layout:
//! `<root>/<image_path>/<index>.png`.

use crate::city::{City, CitySpec};
use crate::render::{Camera, Frame, render};
use crate::route::{AltitudeClass, DistanceClass};
use dreamfly_proto::{Action, Pose};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One OpenFly annotation record, as written. `action` holds ids; released OpenFly data may
/// also hold −1/−2 or 8-D vectors, which [`load_split`] cleans up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    pub image_path: String,
    pub gpt_instruction: String,
    pub action: Vec<serde_json::Value>,
    pub index_list: Vec<String>,
    pub pos: Vec<Vec<f64>>,
    pub yaw: Vec<f64>,
}

/// A validated, cleaned-up episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// Environment name, e.g. `env_sim_bigcity_03`.
    pub env: String,
    pub image_path: String,
    pub instruction: String,
    pub altitude: Option<AltitudeClass>,
    pub distance: Option<DistanceClass>,
    pub actions: Vec<Action>,
    /// Pose of each decision; the last is the goal (OpenFly's `pos[-1]`).
    pub poses: Vec<Pose>,
    pub frames: Vec<String>,
}

impl Episode {
    /// OpenFly's camera: −45° on 'high' routes, level otherwise.
    pub fn pitch_deg(&self) -> f64 {
        self.altitude.map_or(0.0, |a| a.camera_pitch_deg())
    }

    pub fn start(&self) -> Pose {
        self.poses[0]
    }

    pub fn goal(&self) -> [f64; 3] {
        self.poses[self.poses.len() - 1].position()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{file}: not valid JSON for {what}: {reason}")]
    Json { file: PathBuf, what: &'static str, reason: String },
    #[error("{file}: record {index} ({image_path}): {reason}")]
    Record { file: PathBuf, index: usize, image_path: String, reason: String },
    #[error("{file}: {reason}")]
    Frame { file: PathBuf, reason: String },
}

fn read(file: &Path) -> Result<Vec<u8>, DatasetError> {
    std::fs::read(file).map_err(|source| DatasetError::Io { file: file.to_path_buf(), source })
}

/// Maps one released action entry to an action: ids 0–9, −1 (take-off) → Up, −2 (landing)
/// → Down, or an 8-D label vector (forward magnitudes snapped, which fixes Forward 6 m).
pub fn clean_action(v: &serde_json::Value) -> Result<Action, String> {
    if let Some(id) = v.as_i64() {
        return match id {
            -1 => Ok(Action::Up),
            -2 => Ok(Action::Down),
            _ => Action::from_id(id).map_err(|e| e.to_string()),
        };
    }
    if let Some(arr) = v.as_array() {
        let vals: Vec<f32> = arr.iter().filter_map(|x| x.as_f64().map(|f| f as f32)).collect();
        let vec: [f32; 8] = vals.try_into().map_err(|_| format!("action {v} is neither an id nor an 8-D vector"))?;
        return Action::from_label_vector(&vec).map_err(|e| e.to_string());
    }
    Err(format!("action {v} is neither an id nor an 8-D vector"))
}

/// Parses `env/astar_data/<altitude>_<distance>/<run>` for the classes OpenFly encodes there.
fn classes(image_path: &str) -> (Option<AltitudeClass>, Option<DistanceClass>) {
    let cat = image_path.split('/').nth(2).unwrap_or("");
    let mut it = cat.split('_');
    (it.next().and_then(AltitudeClass::from_name), it.next().and_then(DistanceClass::from_name))
}

/// Validates one record and applies the clean-up.
pub fn episode_from_record(r: &Record) -> Result<Episode, String> {
    let n = r.action.len();
    if n == 0 {
        return Err("empty action list".into());
    }
    for (name, len) in [("index_list", r.index_list.len()), ("pos", r.pos.len()), ("yaw", r.yaw.len())] {
        if len != n {
            return Err(format!("{name} has {len} entries but action has {n}"));
        }
    }
    let actions = r
        .action
        .iter()
        .enumerate()
        .map(|(i, v)| clean_action(v).map_err(|e| format!("action[{i}]: {e}")))
        .collect::<Result<Vec<_>, _>>()?;
    let poses = r
        .pos
        .iter()
        .zip(&r.yaw)
        .enumerate()
        .map(|(i, (p, &yaw))| {
            // A few released records carry a 4th value; only x, y, z are positions.
            if p.len() < 3 || p.len() > 4 {
                return Err(format!("pos[{i}] has {} values, expected 3 (or 4)", p.len()));
            }
            let pose = Pose::new(p[0], p[1], p[2], yaw);
            if !pose.is_finite() { Err(format!("pos[{i}]/yaw[{i}] is not finite")) } else { Ok(pose) }
        })
        .collect::<Result<Vec<_>, _>>()?;
    let env = r.image_path.split('/').next().unwrap_or("").to_string();
    if env.is_empty() {
        return Err("image_path has no environment component".into());
    }
    let (altitude, distance) = classes(&r.image_path);
    Ok(Episode {
        env,
        image_path: r.image_path.clone(),
        instruction: r.gpt_instruction.clone(),
        altitude,
        distance,
        actions,
        poses,
        frames: r.index_list.clone(),
    })
}

/// Loads and validates every record of a split file.
pub fn load_split(file: &Path) -> Result<Vec<Episode>, DatasetError> {
    let bytes = read(file)?;
    let records: Vec<Record> = serde_json::from_slice(&bytes).map_err(|e| DatasetError::Json {
        file: file.to_path_buf(),
        what: "a list of OpenFly records",
        reason: e.to_string(),
    })?;
    records
        .iter()
        .enumerate()
        .map(|(index, r)| {
            episode_from_record(r).map_err(|reason| DatasetError::Record {
                file: file.to_path_buf(),
                index,
                image_path: r.image_path.clone(),
                reason,
            })
        })
        .collect()
}

/// Writes episodes as OpenFly records.
pub fn to_record(e: &Episode) -> Record {
    Record {
        image_path: e.image_path.clone(),
        gpt_instruction: e.instruction.clone(),
        action: e.actions.iter().map(|a| serde_json::Value::from(a.id())).collect(),
        index_list: e.frames.clone(),
        pos: e.poses.iter().map(|p| vec![p.x, p.y, p.z]).collect(),
        yaw: e.poses.iter().map(|p| p.yaw).collect(),
    }
}

/// The `envs.json` of a simulator dataset.
pub type Envs = BTreeMap<String, CitySpec>;

pub fn load_envs(file: &Path) -> Result<Envs, DatasetError> {
    let bytes = read(file)?;
    serde_json::from_slice(&bytes).map_err(|e| DatasetError::Json {
        file: file.to_path_buf(),
        what: "an environment map",
        reason: e.to_string(),
    })
}

/// A split of a simulator dataset folder (`<data>/<name>.json` and `<data>/envs.json`, as
/// `dreamfly datagen` writes them) and where its frames come from.
pub fn open_split(data: &Path, name: &str) -> Result<(Vec<Episode>, FrameSource), DatasetError> {
    let episodes = load_split(&data.join(format!("{name}.json")))?;
    let envs = load_envs(&data.join("envs.json"))?;
    Ok((episodes, FrameSource::render(&envs)))
}

/// Every city of a simulator dataset, by environment name.
pub fn cities(envs: &Envs) -> BTreeMap<String, City> {
    envs.iter().map(|(k, spec)| (k.clone(), City::generate(*spec))).collect()
}

/// Where an episode's frames come from.
pub enum FrameSource {
    /// Re-render from the city (simulator data).
    Render { cities: BTreeMap<String, City> },
    /// Read `<root>/<image_path>/<index>.png` (real OpenFly data, or an exported dataset).
    Files { root: PathBuf },
}

impl FrameSource {
    pub fn render(envs: &Envs) -> Self {
        FrameSource::Render { cities: cities(envs) }
    }

    /// Frame `i` of an episode as RGB8, `width`×`height` (files must already be that size).
    pub fn frame(&self, e: &Episode, i: usize, width: u32, height: u32) -> Result<Vec<u8>, DatasetError> {
        let pose = e.poses.get(i).ok_or_else(|| DatasetError::Frame {
            file: PathBuf::from(&e.image_path),
            reason: format!("no frame {i}"),
        })?;
        match self {
            FrameSource::Render { cities } => {
                let city = cities.get(&e.env).ok_or_else(|| DatasetError::Frame {
                    file: PathBuf::from("envs.json"),
                    reason: format!("environment {} is not in envs.json", e.env),
                })?;
                Ok(render(city, &Camera::new(*pose, e.pitch_deg(), width, height)).rgb)
            }
            FrameSource::Files { root } => {
                let file = root.join(&e.image_path).join(format!("{}.png", e.frames[i]));
                let img = image::open(&file)
                    .map_err(|err| DatasetError::Frame { file: file.clone(), reason: err.to_string() })?
                    .into_rgb8();
                if img.dimensions() != (width, height) {
                    return Err(DatasetError::Frame {
                        file,
                        reason: format!("is {:?}, expected {width}x{height}", img.dimensions()),
                    });
                }
                Ok(img.into_raw())
            }
        }
    }
}

/// Writes every frame of the episodes as PNG in OpenFly's layout under `root`.
pub fn export_pngs(
    cities: &BTreeMap<String, City>,
    episodes: &[Episode],
    root: &Path,
    width: u32,
    height: u32,
) -> Result<usize, DatasetError> {
    let mut n = 0;
    for e in episodes {
        let dir = root.join(&e.image_path);
        std::fs::create_dir_all(&dir).map_err(|source| DatasetError::Io { file: dir.clone(), source })?;
        let city = cities.get(&e.env).ok_or_else(|| DatasetError::Frame {
            file: dir.clone(),
            reason: format!("unknown environment {}", e.env),
        })?;
        for (pose, stem) in e.poses.iter().zip(&e.frames) {
            let f: Frame = render(city, &Camera::new(*pose, e.pitch_deg(), width, height));
            let file = dir.join(format!("{stem}.png"));
            image::save_buffer(&file, &f.rgb, width, height, image::ExtendedColorType::Rgb8)
                .map_err(|err| DatasetError::Frame { file, reason: err.to_string() })?;
            n += 1;
        }
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    /// A small file in released OpenFly's shape: −1 take-off, 8-D vectors, a 4-valued pos.
    fn openfly_like() -> serde_json::Value {
        json!([
            {
                "image_path": "env_airsim_16/astar_data/high_short/run_0001",
                "gpt_instruction": "Take off and fly towards the red building, then stop.",
                "action": [-1, 9, [0, 6, 0, 0, 0, 0, 0, 0], [0, 0, 15, 0, 0, 0, 0, 0], 0, -2],
                "index_list": ["0", "1", "2", "3", "4", "5"],
                "pos": [[0, 0, 0], [0, 0, 3], [9, 0, 3], [15, 0, 3, 1.0], [15, 0, 3], [15, 0, 3]],
                "yaw": [0, 0, 0, 0, 0.5, 0.5]
            }
        ])
    }

    #[test]
    fn cleans_up_released_openfly_records() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("train.json");
        std::fs::write(&file, openfly_like().to_string()).unwrap();
        let eps = load_split(&file).unwrap();
        assert_eq!(eps.len(), 1);
        let e = &eps[0];
        use Action::*;
        assert_eq!(e.actions, vec![Up, Forward9, Forward6, TurnLeft, Stop, Down]);
        assert_eq!(
            (e.env.as_str(), e.altitude, e.distance),
            ("env_airsim_16", Some(AltitudeClass::High), Some(DistanceClass::Short))
        );
        assert_eq!(e.pitch_deg(), -45.0);
        assert_eq!(e.goal(), [15.0, 0.0, 3.0]);
    }

    #[test]
    fn reads_frames_from_disk_in_openfly_layout() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("test.json");
        std::fs::write(&file, openfly_like().to_string()).unwrap();
        let e = &load_split(&file).unwrap()[0];
        let frame_dir = dir.path().join(&e.image_path);
        std::fs::create_dir_all(&frame_dir).unwrap();
        image::save_buffer(frame_dir.join("2.png"), &[200u8; 4 * 4 * 3], 4, 4, image::ExtendedColorType::Rgb8).unwrap();
        let src = FrameSource::Files { root: dir.path().to_path_buf() };
        assert_eq!(src.frame(e, 2, 4, 4).unwrap(), vec![200u8; 48]);
        let wrong = src.frame(e, 2, 8, 8).unwrap_err().to_string();
        assert!(wrong.contains("2.png") && wrong.contains("expected 8x8"), "{wrong}");
        assert!(src.frame(e, 3, 4, 4).unwrap_err().to_string().contains("3.png"));
    }

    #[test]
    fn bad_records_name_the_file_and_record() {
        let dir = tempfile::tempdir().unwrap();
        let mut v = openfly_like();
        let good = v[0].clone();
        let mut bad = good.clone();
        bad["yaw"] = json!([0, 0]);
        bad["image_path"] = json!("env_x/astar_data/low_long/run_9");
        v.as_array_mut().unwrap().push(bad);
        let file = dir.path().join("split.json");
        std::fs::write(&file, v.to_string()).unwrap();
        let msg = load_split(&file).unwrap_err().to_string();
        assert!(
            msg.contains("split.json")
                && msg.contains("record 1")
                && msg.contains("run_9")
                && msg.contains("yaw has 2 entries"),
            "{msg}"
        );

        let mut bad_action = good.clone();
        bad_action["action"][1] = json!(12);
        std::fs::write(&file, json!([bad_action]).to_string()).unwrap();
        let msg = load_split(&file).unwrap_err().to_string();
        assert!(msg.contains("record 0") && msg.contains("action[1]"), "{msg}");

        std::fs::write(&file, b"[{\"image_path\": 3,").unwrap();
        let msg = load_split(&file).unwrap_err().to_string();
        assert!(msg.contains("split.json") && msg.contains("not valid JSON"), "{msg}");
        let missing = load_split(&dir.path().join("nope.json")).unwrap_err().to_string();
        assert!(missing.contains("nope.json"), "{missing}");
    }

    #[test]
    fn records_round_trip() {
        let v = openfly_like();
        let r: Vec<Record> = serde_json::from_value(v).unwrap();
        let e = episode_from_record(&r[0]).unwrap();
        let back = episode_from_record(&to_record(&e)).unwrap();
        assert_eq!(back, e);
    }
}
