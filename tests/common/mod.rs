//! What the end-to-end tests share: an expert-replaying policy behind the real plan service,
//! a long benchmark route, and Zenoh sessions on loopback. Each test crate uses a part of it.
#![allow(dead_code)]

use dreamfly_cloud::memory::{DualEncoderRouter, MemoryConfig};
use dreamfly_cloud::serve::batcher::{BatchConfig, Batcher};
use dreamfly_cloud::serve::seal::SnapshotSeal;
use dreamfly_cloud::serve::service::{Decision, DecisionPolicy, PlanService, PolicyInput};
use dreamfly_cloud::serve::zenoh_server;
use dreamfly_edge::replay::replay_chunk;
use dreamfly_proto::transport::ZenohSettings;
use dreamfly_proto::{Action, Termination};
use dreamfly_sim::city::{City, CitySpec, Style};
use dreamfly_sim::dataset::Episode;
use dreamfly_sim::splits::{self, EnvGroup, SplitSpec};
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

/// Test double for the policy: replays the expert, so the flight is long and deterministic.
pub struct Expert(pub Vec<Action>);

impl DecisionPolicy for Expert {
    fn model_id(&self) -> String {
        "test-expert".into()
    }
    fn decide_batch(&self, inputs: &[PolicyInput<'_>]) -> Result<Vec<Decision>, String> {
        Ok(inputs
            .iter()
            .map(|i| {
                let chunk = replay_chunk(&self.0, i.request.step, 4);
                let termination = if chunk[0] == Action::Stop { Termination::ActionStop } else { Termination::None };
                Decision { chunk, p_stop: 0.0, threshold: 0.5, termination, litestop_ms: 0.0 }
            })
            .collect())
    }
}

/// The longest of a few BigCity routes, and its city.
pub fn route() -> (Arc<City>, Episode) {
    let spec = SplitSpec {
        name: "z".into(),
        routes_per_env: 2,
        route_seed: 9,
        envs: vec![EnvGroup { style: Style::BigCity, seeds: vec![4] }],
        ..Default::default()
    };
    let ep = splits::generate(&spec, &|| {}).remove(0).episodes.into_iter().max_by_key(|e| e.actions.len()).unwrap();
    (Arc::new(City::generate(CitySpec::new(4, Style::BigCity))), ep)
}

/// The real plan service (router, memory) with the expert as its policy.
pub fn service(e: &Episode) -> Arc<PlanService> {
    let router = DualEncoderRouter::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("models/router")).unwrap();
    let dim = router.model().cfg.dim;
    Arc::new(PlanService {
        router: Arc::new(router),
        memory: MemoryConfig::default(),
        policy: Arc::new(Expert(e.actions.clone())),
        dim,
        max_steps: 100,
        // Every cloud of a test fleet holds the same key, so one can take over another's episodes.
        seal: SnapshotSeal::with_key("f", [7; 32]),
    })
}

pub async fn open(mode: &str, listen: Vec<String>, connect: Vec<String>) -> zenoh::Session {
    open_as(mode, listen, connect, None).await
}

/// [`open`] with a chosen Zenoh id (hex), so that a cloud instance's name is known in advance.
pub async fn open_as(mode: &str, listen: Vec<String>, connect: Vec<String>, id: Option<&str>) -> zenoh::Session {
    let s = ZenohSettings { mode: mode.into(), listen, connect, ..ZenohSettings::default() };
    let mut config = s.to_config().unwrap();
    if let Some(id) = id {
        config.insert_json5("id", &format!("\"{id}\"")).unwrap();
    }
    zenoh::open(config).await.unwrap()
}

pub type Serving = tokio::task::JoinHandle<Result<(), zenoh_server::ServeError>>;

/// A cloud: a client session on `endpoint` serving `e`'s expert on fleet "f", until aborted.
pub async fn start_cloud(endpoint: &str, e: &Episode) -> (zenoh::Session, Serving) {
    let session = open("client", vec![], vec![endpoint.to_string()]).await;
    let batcher = Batcher::spawn(service(e), BatchConfig::default());
    let serving = tokio::spawn(zenoh_server::serve(session.clone(), "f".into(), batcher));
    (session, serving)
}

/// Once `step` reaches `at`, closes `cloud` (session and serving task), waits `gap` and starts
/// a replacement on `endpoint`. Yields when the first was closed, when the second came up, and
/// the second's serving task.
pub fn replace_cloud_at(
    step: Arc<AtomicU32>,
    at: u32,
    cloud: (zenoh::Session, Serving),
    gap: Duration,
    endpoint: String,
    e: Episode,
) -> tokio::task::JoinHandle<(Instant, Instant, Serving)> {
    tokio::spawn(async move {
        while step.load(Ordering::SeqCst) < at {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let killed = Instant::now();
        cloud.0.close().await.unwrap();
        let _ = cloud.1.await;
        tokio::time::sleep(gap).await;
        let (_, serving) = start_cloud(&endpoint, &e).await;
        (killed, Instant::now(), serving)
    })
}
