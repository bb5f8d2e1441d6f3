//! The secured deployment as separate processes, over two bridged sites: a router with
//! config/zenoh/hub-secure.json5 (usrpwd + ACL) at site A, a second with site-b.json5 connected
//! to it as user `hub`; `dreamfly cloud` at site A logging in as `cloud`; one `dreamfly edge` at
//! each site logging in as its UAV, each flying its route to the end (site B's plans cross the
//! bridge); an edge without credentials cannot join (and `dreamfly router` logs it); the cloud's Prometheus endpoint counts
//! the answers. The routers are `dreamfly router` processes, and in the second test real
//! `zenohd` processes (Eclipse Zenoh's router binary, `cargo install zenohd --version 1.10.2
//! --locked`; `.ci/run` installs it) given by `DREAMFLY_ZENOHD`.

mod port;

use port::free_port;
use std::io::{Read, Write};
use std::path::Path;
use std::process::{Child, Command, Stdio};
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
    let cloud_cfg = dir.path().join("cloud.toml");
    std::fs::write(
        &cloud_cfg,
        format!(
            "fleet = \"fleet0\"\nrouter = \"{}\"\npolicy = \"dreamfly\"\ncheckpoint = \"{}\"\ntext_encoder = \"{}\"\nchunk = 4\nmax_steps = 100\nsnapshot_keys = \"{}\"\n\n[metrics]\nhttp = \"127.0.0.1:{metrics}\"\n\n{}",
            repo("models/router"),
            repo("models/policy"),
            repo("models/text-encoder"),
            dir.path().join("snapshot-keys").display(),
            zenoh_table(port, "cloud")
        ),
    )
    .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let _cloud = spawn(&["cloud", "--config", &cloud_cfg.display().to_string()]);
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
        assert!(log.contains("UsrPwd extension - Recv"), "site B's router did not log the refused login:\n{log}");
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
