//! `dreamfly bench-zenoh`: what Zenoh adds to a plan request over loopback.
//!
//! The same plan service answers the same 128×128 JPEG request in-process and through two
//! Zenoh sessions on 127.0.0.1 (edge listens, cloud connects), alternating so that both see the
//! same machine load; the difference is the transport: encode, TCP loopback, decode, the
//! queryable, the blocking-pool hop.

use crate::stats::quantile;
use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use dreamfly_cloud::memory::{DualEncoderRouter, MemoryConfig};
use dreamfly_cloud::serve::baseline::SamplingBaseline;
use dreamfly_cloud::serve::batcher::{BatchConfig, Batcher};
use dreamfly_cloud::serve::seal::SnapshotSeal;
use dreamfly_cloud::serve::service::{LocalPlanner, PlanService};
use dreamfly_cloud::serve::zenoh_server;
use dreamfly_edge::zenoh_planner::ZenohPlanner;
use dreamfly_proto::{ImageEncoding, ImagePayload, PROTOCOL_VERSION, PlanRequest, Planner};
use dreamfly_sim::city::{City, CitySpec, Style};
use dreamfly_sim::render::{Camera, render};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Args)]
pub struct BenchZenohArgs {
    #[arg(long, default_value_t = 300)]
    requests: usize,
    #[arg(long, default_value = "models/router")]
    router: PathBuf,
    /// Loopback port for the edge session to listen on.
    #[arg(long, default_value_t = 7461)]
    port: u16,
}

pub fn run(a: BenchZenohArgs) -> Result<()> {
    if a.requests < 10 {
        bail!("--requests must be at least 10");
    }
    let router = DualEncoderRouter::load(&a.router).map_err(|e| anyhow!("{e}"))?;
    let dim = router.model().cfg.dim;
    let service = Arc::new(PlanService {
        router: Arc::new(router),
        memory: MemoryConfig::default(),
        policy: Arc::new(SamplingBaseline::random(4, 0)),
        dim,
        max_steps: 100,
        seal: SnapshotSeal::ephemeral("bench")?,
    });
    let city = City::generate(CitySpec::new(0, Style::BigCity));
    let f = render(&city, &Camera::new(dreamfly_proto::Pose::new(0.0, 0.0, 30.0, 0.5), 0.0, 128, 128));
    let image = ImagePayload::encode(ImageEncoding::Jpeg, 128, 128, &f.rgb)?;
    let req = PlanRequest {
        version: PROTOCOL_VERSION,
        uav: "bench".into(),
        episode: "bench".into(),
        step: 0,
        instruction: "fly to the red dome and stop beside it".into(),
        image,
        pose: dreamfly_proto::Pose::new(0.0, 0.0, 30.0, 0.5),
        deadline_ms: 2000,
        sent_at_us: 0,
        memory_snapshot: None,
        vetoed: Vec::new(),
    };
    let endpoint = format!("tcp/127.0.0.1:{}", a.port);
    let runtime = tokio::runtime::Runtime::new().context("cannot start the async runtime")?;
    runtime.block_on(async {
        let open = crate::loopback::session;
        let edge = open(vec![endpoint.clone()], vec![]).await?;
        let cloud = open(vec![], vec![endpoint.clone()]).await?;
        // One UAV: no batching, so the comparison is the transport alone.
        let batcher = Batcher::spawn(service.clone(), BatchConfig::default());
        tokio::spawn(zenoh_server::serve(cloud.clone(), "bench".into(), batcher));
        tokio::time::sleep(Duration::from_millis(500)).await;
        let local = LocalPlanner(service);
        let remote = ZenohPlanner::new(edge.clone(), "bench").await?;
        let (mut l, mut z) = (Vec::new(), Vec::new());
        for i in 0..a.requests + 20 {
            let t = Instant::now();
            local.plan(req.clone()).await.map_err(|e| anyhow!("in-process: {e}"))?;
            let dl = t.elapsed().as_secs_f64() * 1e3;
            let t = Instant::now();
            remote.plan(req.clone()).await.map_err(|e| anyhow!("zenoh: {e}"))?;
            let dz = t.elapsed().as_secs_f64() * 1e3;
            if i >= 20 {
                l.push(dl);
                z.push(dz);
            }
        }
        l.sort_by(f64::total_cmp);
        z.sort_by(f64::total_cmp);
        let (lm, lp, zm, zp) = (quantile(&l, 0.5), quantile(&l, 0.99), quantile(&z, 0.5), quantile(&z, 0.99));
        println!(
            "plan request with a 128x128 JPEG ({} bytes), {} requests each, after 20 warm-up:",
            req.image.data.len(),
            a.requests
        );
        println!("  in-process: median {lm:.3} ms, p99 {lp:.3} ms");
        println!("  zenoh tcp loopback: median {zm:.3} ms, p99 {zp:.3} ms");
        println!("  added by zenoh: median {:.3} ms, p99 {:.3} ms", zm - lm, zp - lp);
        cloud.close().await.map_err(|e| anyhow!("{e}"))?;
        edge.close().await.map_err(|e| anyhow!("{e}"))
    })
}
