//! A flight recorded to MCAP: every request and reply readable back exactly, every topic there
//! with its encoding and schema, a command recorded as received, and an unwritable directory
//! that leaves the flight flying.

use dreamfly_edge::flight::{FlightConfig, Link, Mission};
use dreamfly_edge::recording::{Exchange, fly_recorded, read_exchanges, read_flight};
use dreamfly_edge::replay::ReplayPlanner;
use dreamfly_edge::sim_vehicle::SimVehicle;
use dreamfly_proto::{CameraFrame, CommandKind, OperatorCommand, PROTOCOL_VERSION, Telemetry};
use dreamfly_sim::city::{City, CitySpec, Style};
use dreamfly_sim::dataset::Episode;
use dreamfly_sim::metrics::EndReason;
use dreamfly_sim::splits::{self, EnvGroup, SplitSpec};
use std::collections::BTreeMap;
use std::sync::Arc;

/// A link that counts what reaches it and hands out one command.
#[derive(Default)]
struct Counting {
    telemetry: usize,
    camera: usize,
    command: Option<OperatorCommand>,
}

impl Link for Counting {
    fn telemetry(&mut self, _: Telemetry) {
        self.telemetry += 1;
    }
    fn camera(&mut self, _: CameraFrame) {
        self.camera += 1;
    }
    fn command(&mut self) -> Option<OperatorCommand> {
        self.command.take()
    }
}

/// A short benchmark route, its city and a mission to fly it as `uav0`, episode `ep0`.
fn route() -> (Arc<City>, Episode, Mission) {
    let spec = SplitSpec {
        name: "t".into(),
        routes_per_env: 1,
        route_seed: 5,
        envs: vec![EnvGroup { style: Style::BigCity, seeds: vec![2] }],
        ..Default::default()
    };
    let e = splits::generate(&spec, &|| {}).remove(0).episodes.remove(0);
    let city = Arc::new(City::generate(CitySpec::new(2, Style::BigCity)));
    let mission = Mission { uav: "uav0".into(), episode: "ep0".into(), instruction: e.instruction.clone(), goal: None };
    (city, e, mission)
}

#[tokio::test]
async fn a_flight_is_recorded_whole_and_reads_back_exactly() {
    let (city, e, mission) = route();
    let dir = tempfile::tempdir().unwrap();
    let resume = OperatorCommand {
        version: PROTOCOL_VERSION,
        id: "c1".into(),
        operator: "ana".into(),
        time_us: 1,
        command: CommandKind::Resume,
    };
    let mut link = Counting { command: Some(resume), ..Counting::default() };
    let mut v = SimVehicle::new(city, e.start(), e.pitch_deg(), 64);
    let planner = ReplayPlanner::new(e.actions.clone());
    let cfg = FlightConfig::default();
    let report = fly_recorded(Some(dir.path()), &planner, &mut v, &mission, &cfg, &mut link).await.unwrap();
    assert_eq!(report.end, EndReason::ActionStop);

    let path = dir.path().join("uav0-ep0.mcap");
    let exchanges = read_exchanges(&path).unwrap();
    let requests: Vec<_> =
        exchanges.iter().filter_map(|x| if let Exchange::Request(r) = x { Some(r) } else { None }).collect();
    let replies: Vec<_> =
        exchanges.iter().filter_map(|x| if let Exchange::Reply(r) = x { Some(r) } else { None }).collect();
    assert_eq!(requests.len() as u32, report.requests);
    assert_eq!(replies.len(), report.latencies.len());
    assert_eq!(replies.last().copied(), report.last_reply.as_ref(), "the last reply, byte for byte");
    assert!(requests.iter().zip(&replies).all(|(q, p)| q.step == p.step), "each request followed by its reply");

    // Every topic, with the encodings and schemas Foxglove reads; messages counted per topic.
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a finished file has a summary");
    let mut topics = BTreeMap::new();
    for c in summary.channels.values() {
        let schema = c.schema.as_ref().map(|s| (s.name.clone(), s.encoding.clone()));
        topics.insert(c.topic.clone(), (c.message_encoding.clone(), schema));
    }
    let js = |name: &str| Some((name.to_string(), "jsonschema".to_string()));
    assert_eq!(topics["/plan/request"], ("msgpack".into(), None));
    assert_eq!(topics["/plan/reply"], ("msgpack".into(), None));
    assert_eq!(topics["/decision"], ("json".into(), js("dreamfly.Decision")));
    assert_eq!(topics["/camera"], ("json".into(), js("foxglove.CompressedImage")));
    assert_eq!(topics["/telemetry"], ("json".into(), None));
    assert_eq!(topics["/command"], ("json".into(), None));
    let stats = summary.stats.expect("statistics");
    let count = |topic: &str| {
        let id = summary.channels.values().find(|c| c.topic == topic).unwrap().id;
        stats.channel_message_counts.get(&id).copied().unwrap_or(0) as usize
    };
    assert_eq!(count("/telemetry"), link.telemetry, "every telemetry message the link got");
    assert_eq!(count("/camera"), link.camera, "every camera frame the link got");
    assert_eq!(count("/command"), 1);
    assert_eq!(count("/decision"), replies.len());

    // A camera frame is a CompressedImage whose data is the observation's JPEG.
    let frame =
        mcap::MessageStream::new(&bytes).unwrap().map(|m| m.unwrap()).find(|m| m.channel.topic == "/camera").unwrap();
    let image: serde_json::Value = serde_json::from_slice(&frame.data).unwrap();
    assert_eq!(image["format"], "jpeg");
    use base64::Engine;
    let jpeg = base64::engine::general_purpose::STANDARD.decode(image["data"].as_str().unwrap()).unwrap();
    assert_eq!(&jpeg[..2], &[0xff, 0xd8], "JPEG start of image");
    assert_eq!(requests[0].image.data, jpeg, "the first frame is the first observation");

    // What a viewer reads: every topic decoded, in order.
    let flight = read_flight(&path).unwrap();
    assert_eq!((flight.telemetry.len(), flight.camera.len()), (link.telemetry, link.camera));
    assert_eq!(flight.decisions.len(), replies.len());
    assert!(flight.decisions.iter().zip(&replies).all(|(d, r)| d.step == r.step && d.p_stop == r.p_stop));
    assert_eq!(flight.decisions.last().map(|d| d.termination), report.last_reply.as_ref().map(|r| r.termination));
    assert_eq!(flight.commands.iter().map(|c| c.operator.as_str()).collect::<Vec<_>>(), ["ana"]);
    assert_eq!(flight.camera[0].data, jpeg);
    assert!(flight.telemetry.windows(2).all(|w| w[0].time_us <= w[1].time_us));

    // Cut short (the edge lost power mid-flight): every whole message before the cut.
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let partial = read_exchanges(&cut).unwrap();
    assert!(!partial.is_empty() && partial.len() < exchanges.len());
    assert_eq!(partial[..], exchanges[..partial.len()]);

    // Not an MCAP file, or a missing one: a clear error naming the file.
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"not mcap").unwrap();
    let err = read_exchanges(&junk).unwrap_err().to_string();
    assert!(err.contains("junk.mcap") && err.contains("not an MCAP file"), "{err}");
    assert!(read_exchanges(&dir.path().join("missing.mcap")).unwrap_err().to_string().contains("cannot read"));
}

#[tokio::test]
async fn a_recording_that_cannot_be_made_does_not_ground_the_flight() {
    let (city, e, mission) = route();
    let dir = tempfile::tempdir().unwrap();
    // A file where the directory should be.
    let blocked = dir.path().join("file");
    std::fs::write(&blocked, b"").unwrap();
    let mut v = SimVehicle::new(city, e.start(), e.pitch_deg(), 64);
    let planner = ReplayPlanner::new(e.actions.clone());
    let report =
        fly_recorded(Some(&blocked), &planner, &mut v, &mission, &FlightConfig::default(), &mut |_: Telemetry| {})
            .await
            .unwrap();
    assert_eq!(report.end, EndReason::ActionStop);
}
