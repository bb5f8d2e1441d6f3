//! Real autopilots for the tests: ArduPilot ArduCopter SITL and PX4 with SIH physics, started
//! from `../shared/sitl/` (or `$DREAMFLY_SITL`), each in its own process group in a temporary
//! work folder, stopped when dropped. Where they are absent a test says so and passes: a
//! laptop without them still runs the suite; CI has them.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};

/// The folder holding `arducopter/` and `px4/`, if there is one.
pub fn folder() -> Option<PathBuf> {
    let dir = std::env::var_os("DREAMFLY_SITL")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/sitl"));
    dir.join("arducopter/start-sitl.sh").exists().then_some(dir)
}

/// One running autopilot.
pub struct Sitl {
    child: Child,
    /// Where it writes (eeprom, logs, parameters); removed with it.
    work: tempfile::TempDir,
    /// The MAVLink URL the edge connects with.
    pub url: String,
}

impl Sitl {
    /// The autopilot's console output so far (for a failing test's message).
    pub fn log(&self) -> String {
        let text = std::fs::read_to_string(self.work.path().join("sitl.log")).unwrap_or_default();
        let tail: Vec<&str> = text.lines().rev().take(20).collect();
        tail.into_iter().rev().collect::<Vec<_>>().join("\n")
    }
}

impl Drop for Sitl {
    fn drop(&mut self) {
        // The whole group: the start script and the autopilot it runs.
        let _ = Command::new("kill").arg("--").arg(format!("-{}", self.child.id())).status();
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start(script: PathBuf, instance: u32, url: String) -> Sitl {
    use std::os::unix::process::CommandExt;
    let work = tempfile::tempdir().expect("a temporary folder");
    let log = std::fs::File::create(work.path().join("sitl.log")).expect("the SITL log");
    let child = Command::new("bash")
        .arg(&script)
        .arg(work.path())
        .arg(instance.to_string())
        .current_dir(work.path())
        .stdin(Stdio::null())
        .stdout(log.try_clone().expect("log"))
        .stderr(log)
        .process_group(0)
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {}: {e}", script.display()));
    Sitl { child, work, url }
}

/// ArduCopter SITL instance `instance` (SERIAL0 on TCP 5760 + 10 × instance), or `None` (and a
/// message) where it is absent.
pub fn arducopter(instance: u32) -> Option<Sitl> {
    let Some(dir) = folder() else {
        eprintln!("skipped: no ArduCopter SITL (../shared/sitl or $DREAMFLY_SITL)");
        return None;
    };
    let url = format!("tcpout:127.0.0.1:{}", 5760 + 10 * instance);
    Some(start(dir.join("arducopter/start-sitl.sh"), instance, url))
}

/// PX4 SIH instance `instance` (it sends to UDP 14540 + instance), or `None` (and a message)
/// where it is absent.
pub fn px4(instance: u32) -> Option<Sitl> {
    let Some(dir) = folder().filter(|d| d.join("px4/start_px4_sih.sh").exists()) else {
        eprintln!("skipped: no PX4 SITL (../shared/sitl/px4 or $DREAMFLY_SITL)");
        return None;
    };
    let url = format!("udpin:127.0.0.1:{}", 14540 + instance);
    Some(start(dir.join("px4/start_px4_sih.sh"), instance, url))
}
