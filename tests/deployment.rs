//! The secured deployment as separate processes, over two bridged sites: a router with
//! config/zenoh/hub-secure.json5 (usrpwd + ACL) at site A, a second with site-b.json5 connected
//! to it as user `hub`; `dreamfly cloud` at site A logging in as `cloud`; one `dreamfly edge` at
//! each site logging in as its UAV, each flying its route to the end (site B's plans cross the
//! bridge); an edge without credentials cannot join (and `dreamfly router` logs it); the cloud's Prometheus endpoint counts
//! the answers. The routers are `dreamfly router` processes, and in the second test real
//! `zenohd` processes (Eclipse Zenoh's router binary, `cargo install zenohd --version 1.10.2
//! --locked`; `.ci/run` installs it) given by `DREAMFLY_ZENOHD`.
//!
//! And what one edge process tells the fleet when its cloud process dies (SIGKILL) and comes
//! back: HOVER_FALLBACK at the moment it hovers, with the real cause, no stale FLYING while it
//! hovers, FLYING again once a cloud answers, and a final state when the flight ends.

mod common;
mod port;

use dreamfly_proto::keys::{Topic, UavKey};
use dreamfly_proto::{FlightStatus, Telemetry, decode};
use port::free_port;
use std::io::{Read, Write};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

fn repo(path: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path).display().to_string()
}

/// Kills the process when the test ends, however it ends.
struct Process(Child);

impl Drop for Process {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn(args: &[&str]) -> Process {
    spawn_program(env!("CARGO_BIN_EXE_dreamfly"), args)
}

fn spawn_program(program: &str, args: &[&str]) -> Process {
    let child = Command::new(program)
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("start {program}: {e}"));
    Process(child)
}

/// What an exited process printed, stdout then stderr.
fn printed(p: &mut Process) -> String {
    let mut text = String::new();
    p.0.stdout.take().unwrap().read_to_string(&mut text).unwrap();
    p.0.stderr.take().unwrap().read_to_string(&mut text).unwrap();
    text
}

/// Stops a process that runs until killed, and returns what it printed.
fn stop(mut p: Process) -> String {
    let _ = p.0.kill();
    let _ = p.0.wait();
    printed(&mut p)
}

fn output(mut p: Process, within: Duration) -> (bool, String) {
    let started = Instant::now();
    loop {
        if let Some(status) = p.0.try_wait().unwrap() {
            return (status.success(), printed(&mut p));
        }
        assert!(started.elapsed() < within, "process still running after {within:?}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn zenoh_table(port: u16, role: &str) -> String {
    format!(
        "[zenoh]\nmode = \"client\"\nconnect = [\"tcp/127.0.0.1:{port}\"]\nconfig_file = \"{}\"\n",
        repo(&format!("config/zenoh/{role}-client.json5"))
    )
}

fn edge_config(dir: &Path, uav: &str, index: usize, zenoh: &str) -> String {
    let text = format!(
        "fleet = \"fleet0\"\nuav = \"{uav}\"\n{zenoh}\n[flight]\ndeadline_ms = 2000\nmax_misses = 5\nfailsafe = \"hover\"\nmax_steps = 15\nmax_requests = 40\n\n[route]\nstyle = \"bigcity\"\nseed = 0\nroute_seed = 4\nindex = {index}\n"
    );
    let path = dir.join(format!("{uav}.toml"));
    std::fs::write(&path, text).unwrap();
    path.display().to_string()
}

/// The shipped policy as a `dreamfly cloud` config in `dir`, with its metrics on `metrics` and
/// the `[zenoh]` table given; returns its path.
fn cloud_config(dir: &Path, metrics: u16, zenoh: &str) -> String {
    let text = format!(
        "fleet = \"fleet0\"\nrouter = \"{}\"\npolicy = \"dreamfly\"\ncheckpoint = \"{}\"\ntext_encoder = \"{}\"\nchunk = 4\nmax_steps = 100\nsnapshot_keys = \"{}\"\n\n[metrics]\nhttp = \"127.0.0.1:{metrics}\"\n\n{zenoh}",
        repo("models/router"),
        repo("models/policy"),
        repo("models/text-encoder"),
        dir.join("snapshot-keys").display(),
    );
    let path = dir.join("cloud.toml");
    std::fs::write(&path, text).unwrap();
    path.display().to_string()
}

fn scrape(port: u16) -> String {
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").unwrap();
    let mut body = String::new();
    s.read_to_string(&mut body).unwrap();
    body
}

/// Which program routes: `dreamfly router` or a zenohd binary (same config files).
enum Router<'a> {
    Dreamfly,
    Zenohd(&'a str),
}

impl Router<'_> {
    fn start(&self, config: &str, listen: &str, connect: Option<&str>) -> Process {
        let config = repo(config);
        match self {
            Router::Dreamfly => {
                let mut args = vec!["router", "--config", &config, "--listen", listen];
                args.extend(connect.iter().flat_map(|c| ["--connect", c]));
                spawn(&args)
            }
            Router::Zenohd(bin) => {
                let mut args = vec!["-c", &config, "-l", listen];
                args.extend(connect.iter().flat_map(|c| ["-e", c]));
                spawn_program(bin, &args)
            }
        }
    }
}

#[test]
fn two_bridged_sites_cloud_and_edges_as_processes_with_auth_and_acl() {
    bridged_sites(Router::Dreamfly);
}

#[test]
#[ignore = "needs a zenohd binary: DREAMFLY_ZENOHD=/path/to/zenohd cargo test --test deployment -- --ignored"]
fn the_same_deployment_on_real_zenohd_routers() {
    let bin = std::env::var("DREAMFLY_ZENOHD").expect("DREAMFLY_ZENOHD names the zenohd binary");
    let (ok, version) = output(spawn_program(&bin, &["--version"]), Duration::from_secs(10));
    assert!(ok && version.contains("1.10"), "zenohd 1.10 (the zenoh this project links): {version}");
    bridged_sites(Router::Zenohd(&bin));
}

fn bridged_sites(router: Router) {
    let dir = tempfile::tempdir().unwrap();
    let (port, port_b, metrics) = (free_port(), free_port(), free_port());
    let (hub, site_b) = (format!("tcp/127.0.0.1:{port}"), format!("tcp/127.0.0.1:{port_b}"));
    let _router = router.start("config/zenoh/hub-secure.json5", &hub, None);
    let site_b_router = router.start("config/zenoh/site-b.json5", &site_b, Some(&hub));
    let cloud_cfg = cloud_config(dir.path(), metrics, &zenoh_table(port, "cloud"));
    std::thread::sleep(Duration::from_millis(500));
    let _cloud = spawn(&["cloud", "--config", &cloud_cfg]);
    std::thread::sleep(Duration::from_secs(2));

    // uav0 at site A, uav1 at site B.
    let edges: Vec<(&str, Process)> = [("uav0", port), ("uav1", port_b)]
        .iter()
        .enumerate()
        .map(|(i, (uav, site))| {
            let cfg = edge_config(dir.path(), uav, i, &zenoh_table(*site, uav));
            (*uav, spawn(&["edge", "--config", &cfg]))
        })
        .collect();
    // No credentials: the process cannot open its session and says why.
    let anonymous = format!("[zenoh]\nmode = \"client\"\nconnect = [\"tcp/127.0.0.1:{port_b}\"]\n");
    let rogue_cfg = edge_config(dir.path(), "rogue", 2, &anonymous);
    let (ok, text) = output(spawn(&["edge", "--config", &rogue_cfg]), Duration::from_secs(60));
    assert!(!ok && text.contains("zenoh"), "an unauthenticated edge joined:\n{text}");

    for (uav, p) in edges {
        let (ok, text) = output(p, Duration::from_secs(180));
        assert!(ok, "{uav} failed:\n{text}");
        assert!(text.contains(&format!("{uav}: ")) && text.contains("decisions"), "{uav}:\n{text}");
        // Every plan arrived in time, across the bridge too.
        assert!(text.contains(" 0 hover fallbacks"), "{uav} was not served:\n{text}");
    }
    if matches!(router, Router::Dreamfly) {
        // `dreamfly router` logs the refused login (zenohd logs it only with RUST_LOG=debug).
        let log = stop(site_b_router);
        let refused = log.find("UsrPwd extension - Recv");
        assert!(refused.is_some(), "site B's router did not log the refused login:\n{log}");
        // Zenoh names no peer in that line: the connection it refused was logged, with the
        // peer's address, when it was accepted.
        let connected = log.find("Accepted TCP connection on 127.0.0.1:");
        assert!(connected.is_some() && connected < refused, "the refused peer's address was not logged before:\n{log}");
    }
    let m = scrape(metrics);
    let answered: f64 = m
        .lines()
        .find(|l| l.starts_with("dreamfly_cloud_plan_answers_total{outcome=\"ok\"}"))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0);
    assert!(answered >= 2.0, "the cloud answered the edges: {m}");
}

/// Telemetry as a subscriber in the test saw it: when it arrived, and what it said.
type Seen = Arc<Mutex<Vec<(Instant, Telemetry)>>>;

/// The first telemetry after `from` that satisfies `what`, waiting up to `within`.
async fn first_after(
    seen: &Seen,
    from: usize,
    within: Duration,
    what: impl Fn(&Telemetry) -> bool,
) -> (usize, Instant, Telemetry) {
    let until = Instant::now() + within;
    loop {
        if let Some((i, (at, t))) = seen.lock().unwrap().iter().enumerate().skip(from).find(|(_, (_, t))| what(t)) {
            return (i, *at, t.clone());
        }
        assert!(
            Instant::now() < until,
            "no such telemetry within {within:?}: {:?}",
            seen.lock().unwrap().iter().skip(from).map(|(_, t)| t.status).collect::<Vec<_>>()
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_edge_process_tells_the_truth_when_its_cloud_process_dies_and_returns() {
    let dir = tempfile::tempdir().unwrap();
    let hub = format!("tcp/127.0.0.1:{}", free_port());
    let router = common::open("router", vec![hub.clone()], vec![]).await;
    let seen: Seen = Arc::default();
    let key = UavKey::new("fleet0", "uav0").unwrap().key(Topic::Telemetry);
    let _watch = router
        .declare_subscriber(&key)
        .callback({
            let seen = seen.clone();
            move |sample| {
                if let Ok(t) = decode::<Telemetry>(&sample.payload().to_bytes()) {
                    seen.lock().unwrap().push((Instant::now(), t));
                }
            }
        })
        .await
        .unwrap();
    let client = format!("[zenoh]\nmode = \"client\"\nconnect = [\"{hub}\"]\n");
    let cloud_cfg = cloud_config(dir.path(), free_port(), &client);
    let cloud = spawn(&["cloud", "--config", &cloud_cfg]);
    let edge_cfg = dir.path().join("uav0.toml");
    std::fs::write(
        &edge_cfg,
        format!(
            "fleet = \"fleet0\"\nuav = \"uav0\"\n{client}\n[flight]\ndeadline_ms = 500\nmax_misses = 1000\nfailsafe = \"hover\"\nmax_steps = 10\nmax_requests = 200\n\n[link]\ntelemetry_hz = 10.0\ncamera_hz = 0.0\n\n[route]\nstyle = \"bigcity\"\nseed = 0\nroute_seed = 4\nindex = 0\n"
        ),
    )
    .unwrap();
    let edge = spawn(&["edge", "--config", &edge_cfg.display().to_string()]);

    // Flying on the cloud's plans; then the cloud process is SIGKILLed.
    let (i, _, _) =
        first_after(&seen, 0, Duration::from_secs(60), |t| t.status == FlightStatus::Flying && t.step >= 2).await;
    let killed = Instant::now();
    drop(cloud);
    let (j, hovered, fallback) =
        first_after(&seen, i, Duration::from_secs(5), |t| t.status == FlightStatus::HoverFallback).await;
    // The next decision asks a cloud that is gone: it hovers at once and says so, with why. It
    // asks at most one decision period (the 500 ms deadline) after the kill.
    let reason = fallback.reason.clone().unwrap_or_default();
    eprintln!("HOVER_FALLBACK {:?} after the SIGKILL: {reason}", hovered - killed);
    assert!(
        hovered - killed < Duration::from_millis(500 + 300),
        "HOVER_FALLBACK {:?} after the kill",
        hovered - killed
    );
    assert!(reason.starts_with("no cloud answered"), "the real cause, not a deadline: {reason}");
    // While it hovers, every message (the 10 Hz heartbeat included) says so.
    tokio::time::sleep(Duration::from_secs(2)).await;
    {
        let seen = seen.lock().unwrap();
        let since: Vec<FlightStatus> = seen[j..].iter().map(|(_, t)| t.status).collect();
        assert!(since.len() >= 10, "the heartbeat went on: {since:?}");
        assert!(since.iter().all(|s| *s == FlightStatus::HoverFallback), "a stale state while hovering: {since:?}");
    }

    // A cloud comes back: the flight goes on, then ends with a final state.
    let _cloud = spawn(&["cloud", "--config", &cloud_cfg]);
    let back = seen.lock().unwrap().len();
    let (_, _, resumed) = first_after(&seen, back, Duration::from_secs(60), |t| t.status == FlightStatus::Flying).await;
    assert!(resumed.consecutive_misses == 0, "{resumed:?}");
    let (ok, text) = output(edge, Duration::from_secs(120));
    assert!(ok, "the edge:\n{text}");
    tokio::time::sleep(Duration::from_millis(300)).await;
    let last = seen.lock().unwrap().last().map(|(_, t)| t.clone()).unwrap();
    assert_eq!(last.status, FlightStatus::Stopped, "the flight's final state: {last:?}");
    assert!(last.reason.is_some(), "{last:?}");
    let _ = router.close().await;
}
