//! Codec properties: every message round-trips, and no byte string makes decoding panic.

use dreamfly_proto::*;
use proptest::prelude::*;
use serde_bytes::ByteBuf;

fn name() -> impl Strategy<Value = String> {
    "[A-Za-z0-9_.-]{1,64}"
}

fn pose() -> impl Strategy<Value = Pose> {
    (-1e4..1e4f64, -1e4..1e4f64, -10.0..500.0f64, -std::f64::consts::PI..std::f64::consts::PI)
        .prop_map(|(x, y, z, yaw)| Pose { x, y, z, yaw })
}

fn action() -> impl Strategy<Value = Action> {
    (0..10i64).prop_map(|i| Action::from_id(i).unwrap())
}

fn image() -> impl Strategy<Value = ImagePayload> {
    (
        prop_oneof![Just(ImageEncoding::Jpeg), Just(ImageEncoding::Png)],
        1..512u32,
        1..512u32,
        prop::collection::vec(any::<u8>(), 0..256),
    )
        .prop_map(|(encoding, width, height, data)| ImagePayload { encoding, width, height, data })
}

fn termination() -> impl Strategy<Value = Termination> {
    prop_oneof![
        Just(Termination::None),
        Just(Termination::LiteStop),
        Just(Termination::ActionStop),
        Just(Termination::StepLimit)
    ]
}

fn timing() -> impl Strategy<Value = Timing> {
    (prop::array::uniform6(0.0..1e3f32), 1..64u32).prop_map(|(t, batch_size)| Timing {
        queue_ms: t[0],
        router_ms: t[1],
        memory_ms: t[2],
        sampler_ms: t[3],
        litestop_ms: t[4],
        total_ms: t[5],
        batch_size,
    })
}

fn slot() -> impl Strategy<Value = SlotSummary> {
    (
        0..16u8,
        any::<bool>(),
        any::<bool>(),
        any::<u32>(),
        any::<u32>(),
        prop::array::uniform4(0.0..1.0f32),
        0.0..10.0f32,
        prop::option::of(image()),
    )
        .prop_map(|(index, valid, has_prototype, age, source_step, bbox, utility, crop)| SlotSummary {
            index,
            valid,
            has_prototype,
            age,
            source_step,
            bbox,
            utility,
            crop,
        })
}

fn snapshot() -> impl Strategy<Value = Option<ByteBuf>> {
    prop::option::of(prop::collection::vec(any::<u8>(), 0..512).prop_map(ByteBuf::from))
}

fn plan_request() -> impl Strategy<Value = PlanRequest> {
    let vetoed = prop::collection::vec(action().prop_filter("only moves are vetoed", |a| a.translates()), 0..4);
    (name(), name(), any::<u32>(), ".{0,200}", image(), pose(), any::<u32>(), any::<u64>(), snapshot(), vetoed)
        .prop_map(|(uav, episode, step, instruction, image, pose, deadline_ms, sent_at_us, memory_snapshot, vetoed)| {
            PlanRequest {
                version: PROTOCOL_VERSION,
                uav,
                episode,
                step,
                instruction,
                image,
                pose,
                deadline_ms,
                sent_at_us,
                memory_snapshot,
                vetoed,
            }
        })
}

fn plan_reply() -> impl Strategy<Value = PlanReply> {
    (
        (name(), name(), any::<u32>(), prop::collection::vec(action(), 1..8), action()),
        (
            0.0..=1.0f32,
            0.0..=1.0f32,
            termination(),
            timing(),
            prop::collection::vec(slot(), 0..16),
            snapshot(),
            ".{0,40}",
            any::<u64>(),
        ),
    )
        .prop_map(
            |(
                (uav, episode, step, chunk, action),
                (p_stop, threshold, termination, timing, memory, memory_snapshot, model_id, replied_at_us),
            )| {
                PlanReply {
                    version: PROTOCOL_VERSION,
                    uav,
                    episode,
                    step,
                    chunk,
                    action,
                    p_stop,
                    threshold,
                    termination,
                    timing,
                    memory,
                    memory_snapshot,
                    model_id,
                    replied_at_us,
                }
            },
        )
}

fn status() -> impl Strategy<Value = FlightStatus> {
    prop_oneof![
        Just(FlightStatus::Idle),
        Just(FlightStatus::TakingOff),
        Just(FlightStatus::Flying),
        Just(FlightStatus::HoverFallback),
        Just(FlightStatus::Holding),
        Just(FlightStatus::Stopped),
        Just(FlightStatus::Landing),
        Just(FlightStatus::Landed),
        Just(FlightStatus::LinkLost),
    ]
}

fn telemetry() -> impl Strategy<Value = Telemetry> {
    (
        (name(), any::<u64>(), any::<u64>(), status(), prop::option::of(".{0,40}"), pose(), "[A-Z]{1,10}"),
        (
            prop::option::of(name()),
            any::<u32>(),
            prop::option::of(".{0,80}"),
            prop::option::of(0.0..1e4f32),
            any::<u32>(),
            any::<u32>(),
        ),
        prop::option::of((".{1,20}", any::<bool>(), ".{0,20}")),
        prop::option::of(prop::array::uniform3(-1e4..1e4f64)),
        prop::collection::vec(".{0,50}", 0..4),
        prop::option::of(name()),
    )
        .prop_map(
            |(
                (uav, time_us, seq, status, reason, pose, mode),
                (episode, step, instruction, last_latency_ms, consecutive_misses, collisions),
                ack,
                goal,
                notices,
                world,
            )| {
                Telemetry {
                    version: PROTOCOL_VERSION,
                    uav,
                    time_us,
                    seq,
                    status,
                    reason,
                    pose,
                    mode,
                    episode,
                    step,
                    instruction,
                    last_latency_ms,
                    consecutive_misses,
                    collisions,
                    ack: ack.map(|(command_id, accepted, message)| CommandAck { command_id, accepted, message }),
                    goal,
                    notices,
                    world,
                    battery: None,
                }
            },
        )
}

fn command() -> impl Strategy<Value = OperatorCommand> {
    let kind = prop_oneof![
        "[a-z ]{0,40}[a-z]".prop_map(|instruction| CommandKind::StartMission { instruction }),
        Just(CommandKind::Hover),
        Just(CommandKind::Resume),
        Just(CommandKind::Land),
        Just(CommandKind::ReturnToLaunch),
    ];
    ("[a-f0-9]{1,32}", ".{0,20}", any::<u64>(), kind).prop_map(|(id, operator, time_us, command)| OperatorCommand {
        version: PROTOCOL_VERSION,
        id,
        operator,
        time_us,
        command,
    })
}

proptest! {
    #[test]
    fn plan_request_round_trips(m in plan_request()) {
        prop_assert_eq!(decode::<PlanRequest>(&encode(&m).unwrap()).unwrap(), m);
    }

    #[test]
    fn plan_reply_round_trips(m in plan_reply()) {
        prop_assert_eq!(decode::<PlanReply>(&encode(&m).unwrap()).unwrap(), m);
    }

    #[test]
    fn telemetry_round_trips(m in telemetry()) {
        prop_assert_eq!(decode::<Telemetry>(&encode(&m).unwrap()).unwrap(), m);
    }

    #[test]
    fn command_round_trips(m in command()) {
        prop_assert_eq!(decode::<OperatorCommand>(&encode(&m).unwrap()).unwrap(), m);
    }

    #[test]
    fn event_round_trips(r in plan_reply(), pose in pose(), instruction in ".{0,100}") {
        let m = DecisionEvent {
            version: PROTOCOL_VERSION, uav: r.uav, episode: r.episode, step: r.step, time_us: 1,
            instruction, pose, chunk: r.chunk, action: r.action, p_stop: r.p_stop,
            threshold: r.threshold, termination: r.termination, memory: r.memory,
            timing: r.timing, model_id: r.model_id,
        };
        prop_assert_eq!(decode::<DecisionEvent>(&encode(&m).unwrap()).unwrap(), m);
    }

    /// Random bytes: never a panic, and never a message that fails its own checks.
    #[test]
    fn fuzz_wire_messages_random_bytes(bytes in prop::collection::vec(any::<u8>(), 0..2048)) {
        decode_all(&bytes);
    }

    /// Every message kind, valid, then mutated (cut, flipped, inserted, removed, repeated): the
    /// realistic corruptions. A cut payload never decodes.
    #[test]
    fn fuzz_wire_messages_mutated(
        request in plan_request(), reply in plan_reply(), telemetry in telemetry(), command in command(),
        which in 0..5usize, cut in any::<prop::sample::Index>(), changes in dreamfly_proto::fuzz::mutations(),
    ) {
        let bytes = match which {
            0 => encode(&request).unwrap(),
            1 => encode(&reply).unwrap(),
            2 => encode(&telemetry).unwrap(),
            3 => encode(&command).unwrap(),
            _ => encode(&camera_frame(&reply.uav)).unwrap(),
        };
        let truncated = &bytes[..cut.index(bytes.len())];
        decode_all(truncated);
        prop_assert!(decode::<PlanReply>(truncated).is_err() || which != 1);
        decode_all(&dreamfly_proto::fuzz::apply(&bytes, &changes));
    }

    /// Image payloads: real JPEG and PNG bytes mutated, under any declared size. Decoding never
    /// panics, and what decodes has exactly the declared size.
    #[test]
    fn fuzz_images(png in any::<bool>(), side in 1..64u32, w in 1..80u32, h in 1..80u32, seed in any::<u8>(), changes in dreamfly_proto::fuzz::mutations()) {
        let rgb: Vec<u8> = (0..side * side * 3).map(|i| (i as u8).wrapping_mul(seed | 1)).collect();
        let encoding = if png { ImageEncoding::Png } else { ImageEncoding::Jpeg };
        let valid = ImagePayload::encode(encoding, side, side, &rgb).unwrap();
        for (width, height) in [(side, side), (w, h)] {
            let img = ImagePayload { encoding, width, height, data: dreamfly_proto::fuzz::apply(&valid.data, &changes) };
            if let Ok(decoded) = img.decode() {
                prop_assert_eq!((decoded.width, decoded.height), (width, height));
            }
        }
    }
}

fn camera_frame(uav: &str) -> CameraFrame {
    let rgb = vec![50u8; 16 * 16 * 3];
    CameraFrame {
        version: PROTOCOL_VERSION,
        uav: uav.to_string(),
        time_us: 1,
        step: 2,
        pose: Pose { x: 1.0, y: 2.0, z: 30.0, yaw: 0.0 },
        image: ImagePayload::encode(ImageEncoding::Jpeg, 16, 16, &rgb).unwrap(),
    }
}

fn decode_all(bytes: &[u8]) {
    let _ = decode::<PlanRequest>(bytes);
    let _ = decode::<PlanReply>(bytes);
    let _ = decode::<Telemetry>(bytes);
    let _ = decode::<DecisionEvent>(bytes);
    let _ = decode::<CameraFrame>(bytes);
    let _ = decode::<OperatorCommand>(bytes);
    let _ = decode::<ErrorReply>(bytes);
}

fn sample_request() -> PlanRequest {
    let rgb = vec![100u8; 8 * 8 * 3];
    PlanRequest {
        version: PROTOCOL_VERSION,
        uav: "uav0".into(),
        episode: "ep1".into(),
        step: 3,
        instruction: "fly to the red tower".into(),
        image: ImagePayload::encode(ImageEncoding::Jpeg, 8, 8, &rgb).unwrap(),
        pose: Pose::new(1.0, 2.0, 30.0, 0.5),
        deadline_ms: 500,
        sent_at_us: 42,
        memory_snapshot: None,
        vetoed: Vec::new(),
    }
}

#[test]
fn wrong_version_is_named() {
    let mut m = sample_request();
    m.version = 7;
    let err = decode::<PlanRequest>(&encode(&m).unwrap()).unwrap_err();
    assert_eq!(err, DecodeError::WrongVersion { got: 7 });
}

#[test]
fn wrong_types_and_missing_fields_are_malformed() {
    #[derive(serde::Serialize)]
    struct Liar {
        version: u16,
        uav: u32,
    }
    let err = decode::<PlanRequest>(&encode(&Liar { version: PROTOCOL_VERSION, uav: 5 }).unwrap()).unwrap_err();
    assert!(matches!(err, DecodeError::Malformed { message: "PlanRequest", .. }), "{err}");
    #[derive(serde::Serialize)]
    struct NoVersion {
        uav: String,
    }
    assert!(matches!(
        decode::<PlanRequest>(&encode(&NoVersion { uav: "a".into() }).unwrap()),
        Err(DecodeError::Malformed { .. })
    ));
    assert_eq!(decode::<PlanRequest>(&[]), Err(DecodeError::Empty));
}

#[test]
fn absurd_sizes_are_refused() {
    let mut m = sample_request();
    m.image.width = 1_000_000;
    let err = decode::<PlanRequest>(&encode(&m).unwrap()).unwrap_err();
    assert!(matches!(&err, DecodeError::Invalid { reason, .. } if reason.starts_with("image")), "{err}");
    let mut m = sample_request();
    m.uav = "a/b".into();
    assert!(matches!(decode::<PlanRequest>(&encode(&m).unwrap()), Err(DecodeError::Invalid { .. })));
    let big = vec![0u8; codec::MAX_PAYLOAD_BYTES + 1];
    assert_eq!(decode::<PlanRequest>(&big), Err(DecodeError::TooLarge(big.len())));
    // A header that claims a 4 GB binary inside a tiny payload fails without allocating it.
    let mut lie = encode(&sample_request()).unwrap();
    lie.extend_from_slice(&[0xc6, 0xff, 0xff, 0xff, 0xff]);
    let _ = decode::<PlanRequest>(&lie);
}

#[test]
fn image_bytes_that_are_not_an_image_fail_at_decode() {
    let mut m = sample_request();
    m.image.data = b"definitely not a jpeg".to_vec();
    let m = decode::<PlanRequest>(&encode(&m).unwrap()).unwrap();
    assert!(matches!(m.image.decode(), Err(ImageError::NotAnImage { .. })));
}

#[test]
fn python_friendly_shape() {
    // Maps with field names, actions as ids, enums as strings: what docs/protocol.md promises.
    let reply = PlanReply {
        version: PROTOCOL_VERSION,
        uav: "u".into(),
        episode: "e".into(),
        step: 0,
        chunk: vec![Action::Forward9, Action::TurnLeft],
        action: Action::Forward9,
        p_stop: 0.25,
        threshold: 0.5,
        termination: Termination::None,
        timing: Timing::default(),
        memory: vec![],
        memory_snapshot: None,
        model_id: "m".into(),
        replied_at_us: 0,
    };
    let value: rmpv::Value = rmp_serde::from_slice(&encode(&reply).unwrap()).unwrap();
    let map = value.as_map().unwrap();
    let get = |k: &str| map.iter().find(|(key, _)| key.as_str() == Some(k)).map(|(_, v)| v.clone()).unwrap();
    assert_eq!(get("chunk"), rmpv::Value::Array(vec![9.into(), 2.into()]));
    assert_eq!(get("termination").as_str(), Some("none"));
    let cmd = OperatorCommand {
        version: PROTOCOL_VERSION,
        id: "1".into(),
        operator: "op".into(),
        time_us: 0,
        command: CommandKind::StartMission { instruction: "go".into() },
    };
    let v: rmpv::Value = rmp_serde::from_slice(&encode(&cmd).unwrap()).unwrap();
    let c = v.as_map().unwrap().iter().find(|(k, _)| k.as_str() == Some("command")).unwrap().1.clone();
    assert!(c.as_map().unwrap().iter().any(|(k, v)| k.as_str() == Some("kind") && v.as_str() == Some("start_mission")));
}
