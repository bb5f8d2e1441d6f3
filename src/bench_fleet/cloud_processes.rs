//! Cloud instances as `dreamfly cloud` processes for `bench-fleet --clouds N`: each a client of
//! the benchmark's router, with one planning worker, pinned to one core with `taskset` when
//! asked, all sealing with one key file so that any can answer any UAV's next step.

use anyhow::{Context, Result, anyhow, bail};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// What every instance is started with.
pub struct Spec {
    /// The router the instances connect to.
    pub endpoint: String,
    pub models: crate::models::ModelArgs,
    /// Pin instance i to core i (mod the cores there are).
    pub pin: bool,
}

/// The running instances; dropping this kills them and removes their files.
pub struct CloudProcesses {
    spec: Spec,
    dir: tempfile::TempDir,
    instances: Vec<Instance>,
}

struct Instance {
    child: Option<Child>,
    metrics: String,
    core: Option<usize>,
    log: PathBuf,
}

/// What one instance had done at some moment: plans answered and CPU time used.
#[derive(Clone, Copy, Debug)]
pub struct Usage {
    pub plans: u64,
    pub cpu_s: f64,
}

impl CloudProcesses {
    pub fn new(spec: Spec) -> Result<Self> {
        let dir =
            tempfile::Builder::new().prefix("dreamfly-bench-fleet").tempdir().context("no temporary directory")?;
        Ok(CloudProcesses { spec, dir, instances: Vec::new() })
    }

    /// Starts one more instance (it is serving once its liveliness token shows).
    pub fn start(&mut self) -> Result<()> {
        let i = self.instances.len();
        // A port the OS has just handed out and taken back: free unless another process grabs it
        // in the moment before the instance binds it (then the instance exits and says so).
        let port =
            std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).context("no free port")?.port();
        let metrics = format!("127.0.0.1:{port}");
        let config = self.dir.path().join(format!("cloud-{i}.toml"));
        std::fs::write(&config, self.config(&metrics)?).context("cannot write a cloud config")?;
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let core = self.spec.pin.then_some(i % cores);
        let exe = std::env::current_exe().context("cannot find the dreamfly binary")?;
        let mut cmd = match core {
            Some(core) => {
                let mut c = Command::new("taskset");
                c.arg("-c").arg(core.to_string()).arg(exe);
                c
            }
            None => Command::new(exe),
        };
        let log = self.dir.path().join(format!("cloud-{i}.log"));
        let out = std::fs::File::create(&log).context("cannot create a cloud log")?;
        let child = cmd
            .arg("cloud")
            .arg("--config")
            .arg(&config)
            .env("RAYON_NUM_THREADS", "1")
            .stdout(out.try_clone()?)
            .stderr(out)
            .stdin(Stdio::null())
            .spawn()
            .with_context(|| {
                format!(
                    "cannot start cloud instance {i}{}",
                    if core.is_some() { " (is taskset installed?)" } else { "" }
                )
            })?;
        self.instances.push(Instance { child: Some(child), metrics, core, log });
        Ok(())
    }

    /// Fails if an instance that should be running has exited, with the end of its log.
    pub fn check_alive(&mut self) -> Result<()> {
        for (i, inst) in self.instances.iter_mut().enumerate() {
            if let Some(child) = inst.child.as_mut()
                && let Some(status) = child.try_wait()?
            {
                let log = std::fs::read_to_string(&inst.log).unwrap_or_default();
                let tail: Vec<_> = log.lines().rev().take(10).collect();
                bail!(
                    "cloud instance {i} exited ({status}):\n{}",
                    tail.into_iter().rev().collect::<Vec<_>>().join("\n")
                );
            }
        }
        Ok(())
    }

    /// Kills the first instance still running (SIGKILL: no goodbye on the network).
    pub fn kill_one(&mut self) -> Result<usize> {
        let i = self.instances.iter().position(|x| x.child.is_some());
        self.kill(i)
    }

    /// Kills the newest instance still running (SIGKILL), as `kill_one` the oldest.
    pub fn kill_newest(&mut self) -> Result<usize> {
        let i = self.instances.iter().rposition(|x| x.child.is_some());
        self.kill(i)
    }

    fn kill(&mut self, i: Option<usize>) -> Result<usize> {
        let i = i.ok_or_else(|| anyhow!("no cloud instance left to kill"))?;
        if let Some(mut child) = self.instances[i].child.take() {
            child.kill().context("cannot kill a cloud instance")?;
            let _ = child.wait();
        }
        Ok(i)
    }

    /// The resident memory of each instance started, in start order (`None` once killed).
    pub fn rss_mib(&self) -> Vec<Option<f64>> {
        self.instances.iter().map(|inst| inst.child.as_ref().and_then(|c| rss_mib(c.id()).ok())).collect()
    }

    pub fn running(&self) -> usize {
        self.instances.iter().filter(|x| x.child.is_some()).count()
    }

    /// Every instance started, in start order, with its core and (while it runs) its usage.
    pub fn sample(&self) -> Vec<(Option<usize>, Option<Usage>)> {
        self.instances
            .iter()
            .map(|inst| {
                let usage = inst
                    .child
                    .as_ref()
                    .and_then(|c| Some(Usage { plans: plans(&inst.metrics).ok()?, cpu_s: cpu_seconds(c.id()).ok()? }));
                (inst.core, usage)
            })
            .collect()
    }

    fn config(&self, metrics: &str) -> Result<String> {
        let path = |p: &Path| -> Result<String> {
            let p = std::path::absolute(p).with_context(|| format!("bad path {}", p.display()))?;
            Ok(toml::Value::String(p.display().to_string()).to_string())
        };
        Ok(format!(
            "fleet = \"fleet\"\nrouter = {}\npolicy = \"dreamfly\"\ncheckpoint = {}\ntext_encoder = {}\nchunk = 4\n\
             max_steps = 100\nsnapshot_keys = {}\n\n[batch]\nmax_batch = 1\nmax_wait_ms = 0.0\nworkers = 1\n\n\
             [metrics]\nhttp = \"{metrics}\"\n\n[zenoh]\nmode = \"client\"\nconnect = [\"{}\"]\n",
            path(&self.spec.models.router)?,
            path(&self.spec.models.model)?,
            path(&self.spec.models.text_encoder)?,
            path(&self.dir.path().join("snapshot-keys"))?,
            self.spec.endpoint,
        ))
    }
}

impl Drop for CloudProcesses {
    fn drop(&mut self) {
        for inst in &mut self.instances {
            if let Some(mut child) = inst.child.take() {
                let _ = child.kill();
                let _ = child.wait();
            }
        }
    }
}

/// The `ok` answers on an instance's `/metrics`.
fn plans(addr: &str) -> Result<u64> {
    let mut s = std::net::TcpStream::connect(addr)?;
    s.set_read_timeout(Some(Duration::from_secs(2)))?;
    write!(s, "GET /metrics HTTP/1.0\r\nHost: {addr}\r\n\r\n")?;
    let mut body = String::new();
    s.read_to_string(&mut body)?;
    body.lines()
        .find_map(|l| l.strip_prefix("dreamfly_cloud_plan_answers_total{outcome=\"ok\"} "))
        .map_or(Ok(0), |n| n.trim().parse().map_err(|e| anyhow!("metrics from {addr}: {e}")))
}

/// Resident memory of process `pid` (Linux `/proc/<pid>/status` VmRSS), MiB.
pub fn rss_mib(pid: u32) -> Result<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))?;
    let kb = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .ok_or_else(|| anyhow!("no VmRSS in /proc/{pid}/status"))?;
    Ok(kb / 1024.0)
}

/// User + system CPU time of process `pid` so far (Linux `/proc/<pid>/stat`).
fn cpu_seconds(pid: u32) -> Result<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))?;
    // Fields after the command name (which may hold spaces, so split after its ')').
    let rest = stat.rsplit_once(')').map(|(_, r)| r).ok_or_else(|| anyhow!("bad /proc/{pid}/stat"))?;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| -> Result<f64> { Ok(fields.get(i).ok_or_else(|| anyhow!("short stat"))?.parse::<f64>()?) };
    // utime and stime are fields 14 and 15 of the whole line, 12 and 13 after the name.
    // SAFETY: sysconf reads a constant of the running system.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    Ok((ticks(11)? + ticks(12)?) / hz)
}

/// Waits until `n` instances hold their liveliness tokens on `session`.
pub async fn wait_for(session: &zenoh::Session, clouds: &mut CloudProcesses, n: usize) -> Result<()> {
    let key = dreamfly_proto::keys::cloud_liveliness_all("fleet")?;
    let until = Instant::now() + Duration::from_secs(120);
    loop {
        clouds.check_alive()?;
        let replies =
            session.liveliness().get(&key).timeout(Duration::from_millis(500)).await.map_err(|e| anyhow!("{e}"))?;
        let mut live = 0;
        while let Ok(r) = replies.recv_async().await {
            live += r.result().is_ok() as usize;
        }
        if live >= n {
            return Ok(());
        }
        if Instant::now() > until {
            bail!("{live} of {n} cloud instances came up within 120 s");
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}
