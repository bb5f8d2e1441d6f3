//! Top-down maps the console draws UAVs over: `<world>.png` with `<world>.json` beside it
//! (`{"x_min", "x_max", "y_min", "y_max"}`, the world rectangle the image covers, metres) in
//! the console's `maps` directory, looked up by the world name in a UAV's telemetry.
//! `dreamfly sim map --console-dir DIR` writes them for simulator cities; a UAV with no world,
//! or one with no map here, is drawn on a grid in metres.

use std::path::PathBuf;

/// Where the maps are (`None`: every UAV on the grid).
#[derive(Debug, Default)]
pub struct Maps {
    dir: Option<PathBuf>,
}

/// A map file: `<world>.png` or `<world>.json`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MapFile {
    /// The image.
    Png,
    /// Its bounds.
    Json,
}

impl MapFile {
    /// Its HTTP content type.
    pub fn content_type(self) -> &'static str {
        match self {
            MapFile::Png => "image/png",
            MapFile::Json => "application/json",
        }
    }
}

/// A world name is a key chunk's alphabet: letters, digits, `-` and `_`, 1..=64 bytes.
fn valid_world(w: &str) -> bool {
    (1..=64).contains(&w.len()) && w.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

impl Maps {
    /// Maps from `dir`.
    pub fn new(dir: Option<PathBuf>) -> Self {
        Maps { dir }
    }

    /// Reads `file` (`<world>.png` or `<world>.json`); `None` when there is no such map or the
    /// name is not one (never a path outside the directory). Blocking: small files.
    pub fn read(&self, file: &str) -> Option<(MapFile, Vec<u8>)> {
        let dir = self.dir.as_ref()?;
        let (world, kind) = match (file.strip_suffix(".png"), file.strip_suffix(".json")) {
            (Some(w), _) => (w, MapFile::Png),
            (_, Some(w)) => (w, MapFile::Json),
            _ => return None,
        };
        if !valid_world(world) {
            return None;
        }
        std::fs::read(dir.join(file)).ok().map(|b| (kind, b))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_a_worlds_files_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("env_sim_grid_01.json"), b"{}").unwrap();
        std::fs::write(dir.path().join("secret.txt"), b"x").unwrap();
        let maps = Maps::new(Some(dir.path().to_path_buf()));
        assert_eq!(maps.read("env_sim_grid_01.json"), Some((MapFile::Json, b"{}".to_vec())));
        for absent in ["env_sim_grid_01.png", "secret.txt", "../secret.json", "a/b.json", ".json"] {
            assert_eq!(maps.read(absent), None, "{absent}");
        }
        assert_eq!(Maps::new(None).read("env_sim_grid_01.json"), None);
    }
}
