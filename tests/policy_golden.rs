//! Golden test: the shipped checkpoint, a fixed observation and seed give the same chunk and
//! p_stop on every run, and the values recorded in `tests/golden/policy.json`.
//!
//! After retraining `models/policy`, refresh the record with
//! `UPDATE_GOLDEN=1 cargo test --test policy_golden` and commit it with the checkpoint.

use dreamfly_cloud::memory::DualEncoderRouter;
use dreamfly_cloud::policy::DreamFlyPlanner;
use dreamfly_cloud::serve::seal::SnapshotSeal;
use dreamfly_cloud::serve::service::PlanService;
use dreamfly_proto::{Action, ImageEncoding, ImagePayload, PROTOCOL_VERSION, PlanRequest, Pose};
use dreamfly_sim::city::{City, CitySpec, Style};
use dreamfly_sim::render::{Camera, render};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Arc;

#[derive(Debug, PartialEq, Serialize, Deserialize)]
struct Golden {
    model_id: String,
    chunks: Vec<Vec<Action>>,
    p_stop: Vec<f32>,
}

fn service() -> PlanService {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let router = DualEncoderRouter::load(&root.join("models/router")).unwrap();
    let planner =
        DreamFlyPlanner::load(&root.join("models/policy"), router.vocab().clone(), &root.join("models/text-encoder"))
            .unwrap();
    let dim = router.model().cfg.dim;
    PlanService {
        router: Arc::new(router),
        memory: Default::default(),
        policy: Arc::new(planner),
        dim,
        max_steps: 100,
        seal: SnapshotSeal::ephemeral("golden").unwrap(),
    }
}

/// Three decisions of one episode along a fixed straight flight, snapshots chained.
fn run(svc: &PlanService) -> Golden {
    let city = City::generate(CitySpec::new(0, Style::BigCity));
    let mut out = Golden { model_id: String::new(), chunks: vec![], p_stop: vec![] };
    let mut snapshot = None;
    for step in 0..3u32 {
        let pose = Pose::new(10.0 + 9.0 * step as f64, -20.0, 30.0, 0.4);
        let f = render(&city, &Camera::new(pose, 0.0, 128, 128));
        let req = PlanRequest {
            version: PROTOCOL_VERSION,
            uav: "golden".into(),
            episode: "golden-0".into(),
            step,
            instruction: "Fly forward about 30 metres, turn slightly left and stop next to the red tower.".into(),
            image: ImagePayload::encode(ImageEncoding::Png, 128, 128, &f.rgb).unwrap(),
            pose,
            deadline_ms: 1000,
            sent_at_us: 0,
            memory_snapshot: snapshot.take(),
            vetoed: Vec::new(),
        };
        let (reply, _) = svc.handle(&req).unwrap();
        out.model_id = reply.model_id.clone();
        out.chunks.push(reply.chunk.clone());
        out.p_stop.push(reply.p_stop);
        snapshot = reply.memory_snapshot;
    }
    out
}

#[test]
fn shipped_policy_is_deterministic_and_matches_the_record() {
    let svc = service();
    let a = run(&svc);
    assert_eq!(a, run(&svc), "two runs in one process differ");
    assert_eq!(a, run(&service()), "a second load differs");
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/policy.json");
    if std::env::var_os("UPDATE_GOLDEN").is_some() {
        std::fs::write(&file, serde_json::to_string_pretty(&a).unwrap()).unwrap();
        return;
    }
    let want: Golden = serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    assert_eq!(a.model_id, want.model_id, "the checkpoint changed: refresh the record (see the module doc)");
    assert_eq!(a.chunks, want.chunks);
    for (x, y) in a.p_stop.iter().zip(&want.p_stop) {
        assert!((x - y).abs() < 1e-4, "p_stop {x} vs recorded {y}");
    }
}
