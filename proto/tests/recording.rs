//! A flight recording read back after corruption: the console lists and opens whatever files
//! sit in its recordings directory, so a mutated MCAP file must give an error or the messages
//! before the damage, never a panic.

use dreamfly_proto::recording::{Recorder, read_exchanges, read_flight};
use dreamfly_proto::*;
use proptest::prelude::*;

/// A small real recording: two exchanges, telemetry, a command and a camera frame.
fn recording(dir: &std::path::Path) -> Vec<u8> {
    let path = dir.join("valid.mcap");
    let mut r = Recorder::create(&path).unwrap();
    let rgb = vec![90u8; 8 * 8 * 3];
    let image = ImagePayload::encode(ImageEncoding::Jpeg, 8, 8, &rgb).unwrap();
    for step in 0..2 {
        let req = PlanRequest {
            version: PROTOCOL_VERSION,
            uav: "uav0".into(),
            episode: "ep".into(),
            step,
            instruction: "fly to the tower".into(),
            image: image.clone(),
            pose: Pose::new(1.0, 2.0, 30.0, 0.0),
            deadline_ms: 500,
            sent_at_us: 1,
            memory_snapshot: None,
            vetoed: Vec::new(),
        };
        r.request(&req);
        r.answer(step, &Err(planner::PlanError::Timeout { after_ms: 500 }), 500.0);
    }
    r.command(&OperatorCommand {
        version: PROTOCOL_VERSION,
        id: "c1".into(),
        operator: "alice".into(),
        time_us: 2,
        command: CommandKind::Hover,
    });
    r.camera(&CameraFrame {
        version: PROTOCOL_VERSION,
        uav: "uav0".into(),
        time_us: 3,
        step: 1,
        pose: Pose::new(1.0, 2.0, 30.0, 0.0),
        image,
    });
    std::fs::read(r.finish().unwrap()).unwrap()
}

proptest! {
    #[test]
    fn fuzz_recordings(changes in dreamfly_proto::fuzz::mutations()) {
        let dir = tempfile::tempdir().unwrap();
        let valid = recording(dir.path());
        let path = dir.path().join("mutated.mcap");
        std::fs::write(&path, dreamfly_proto::fuzz::apply(&valid, &changes)).unwrap();
        let _ = read_flight(&path);
        let _ = read_exchanges(&path);
    }
}
