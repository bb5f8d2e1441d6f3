//! End-to-end: the `dreamfly` binary as a user runs it, including its errors on bad input.

mod port;

use std::path::Path;
use std::process::{Command, Output};

fn dreamfly(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dreamfly")).args(args).current_dir(cwd).output().expect("run dreamfly")
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// A few routes in two cities: seconds to generate.
const TINY: &str = include_str!("fixtures/datagen-tiny.toml");

#[test]
fn render_writes_a_frame_with_depth_and_instances() {
    let dir = tempfile::tempdir().unwrap();
    let o = dreamfly(
        &[
            "sim",
            "render",
            "--seed",
            "3",
            "--style",
            "smallcity",
            "--width",
            "64",
            "--height",
            "48",
            "--pitch",
            "-45",
            "--out",
            "f.png",
            "--depth",
            "d.png",
            "--instances",
            "i.png",
        ],
        dir.path(),
    );
    assert!(o.status.success(), "{}", text(&o));
    for f in ["f.png", "d.png", "i.png"] {
        let img = image::open(dir.path().join(f)).unwrap();
        assert_eq!((img.width(), img.height()), (64, 48), "{f}");
    }
    let rgb = image::open(dir.path().join("f.png")).unwrap().into_rgb8();
    let distinct: std::collections::BTreeSet<[u8; 3]> = rgb.pixels().map(|p| p.0).collect();
    assert!(distinct.len() > 50, "a city, not a flat colour: {} colours", distinct.len());
}

#[test]
fn sim_map_writes_the_consoles_map_of_a_city_with_its_bounds() {
    let dir = tempfile::tempdir().unwrap();
    let o = dreamfly(
        &["sim", "map", "--style", "smallcity", "--seed", "3", "--size", "64", "--console-dir", "maps"],
        dir.path(),
    );
    assert!(o.status.success(), "{}", text(&o));
    let png = image::open(dir.path().join("maps/env_sim_smallcity_03.png")).unwrap();
    assert_eq!((png.width(), png.height()), (64, 64));
    let bounds: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("maps/env_sim_smallcity_03.json")).unwrap()).unwrap();
    let (x0, x1) = (bounds["x_min"].as_f64().unwrap(), bounds["x_max"].as_f64().unwrap());
    assert!(x0 < 0.0 && x1 == -x0 && bounds["y_max"].as_f64() == Some(x1), "{bounds}");
}

#[test]
fn unknown_style_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let o = dreamfly(&["sim", "render", "--style", "megacity"], dir.path());
    assert!(!o.status.success());
    let t = text(&o);
    assert!(t.contains("megacity") && t.contains("bigcity") && t.contains("smallcity"), "{t}");
}

#[test]
fn datagen_check_and_corrupt_files() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("tiny.toml"), TINY).unwrap();
    let o = dreamfly(&["datagen", "--config", "tiny.toml", "--out", "data", "--png", "--resolution", "32"], dir.path());
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    assert!(t.contains("collisions   0") && t.contains("calibration"), "{t}");
    let data = dir.path().join("data");
    let envs: serde_json::Value = serde_json::from_slice(&std::fs::read(data.join("envs.json")).unwrap()).unwrap();
    assert!(envs.get("env_sim_bigcity_00").is_some() && envs.get("env_sim_smallcity_100").is_some(), "{envs}");
    let records: serde_json::Value = serde_json::from_slice(&std::fs::read(data.join("train.json")).unwrap()).unwrap();
    let first = &records[0];
    for k in ["image_path", "gpt_instruction", "action", "index_list", "pos", "yaw"] {
        assert!(first.get(k).is_some(), "record lacks {k}");
    }
    let frame = data
        .join(first["image_path"].as_str().unwrap())
        .join(format!("{}.png", first["index_list"][0].as_str().unwrap()));
    assert!(frame.exists(), "PNG export in OpenFly's layout: {}", frame.display());

    let o = dreamfly(&["check", "--data", "data", "--split", "train"], dir.path());
    assert!(o.status.success() && text(&o).contains("SR 1.000"), "{}", text(&o));

    // A record whose lists disagree: the error names the file and the record.
    let mut bad = records.clone();
    bad[2]["yaw"].as_array_mut().unwrap().pop();
    std::fs::write(data.join("broken.json"), serde_json::to_vec(&bad).unwrap()).unwrap();
    let o = dreamfly(&["check", "--data", "data", "--split", "broken"], dir.path());
    let t = text(&o);
    assert!(!o.status.success() && t.contains("broken.json") && t.contains("record 2") && t.contains("yaw has"), "{t}");

    // A truncated file.
    let bytes = std::fs::read(data.join("train.json")).unwrap();
    std::fs::write(data.join("cut.json"), &bytes[..bytes.len() / 2]).unwrap();
    let o = dreamfly(&["check", "--data", "data", "--split", "cut"], dir.path());
    let t = text(&o);
    assert!(!o.status.success() && t.contains("cut.json") && t.contains("not valid JSON"), "{t}");
}

#[test]
fn bad_config_names_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("bad.toml"), TINY.replace("route_seed = 1", "route_seed = 1\nroutes = 9")).unwrap();
    let o = dreamfly(&["datagen", "--config", "bad.toml", "--out", "d"], dir.path());
    let t = text(&o);
    assert!(!o.status.success() && t.contains("bad.toml") && t.contains("routes"), "{t}");
}

fn repo(path: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path).display().to_string()
}

fn free_port() -> String {
    port::free_port().to_string()
}

#[test]
fn demo_flies_three_uavs_over_zenoh_with_the_shipped_policy() {
    let dir = tempfile::tempdir().unwrap();
    let (model, router, port, console) = (repo("models/policy"), repo("models/router"), free_port(), free_port());
    let args = ["demo", "--out-dir", "demo", "--model", &model, "--router", &router, "--port", &port];
    let o = dreamfly(&[&args[..], &["--console-port", &console, "--pace-ms", "0"]].concat(), dir.path());
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains(&format!("console: http://127.0.0.1:{console}/")), "{t}");
    assert!(t.contains("DreamFly over Zenoh, 3 UAVs") && t.contains("SR") && t.contains("dreamfly@"), "{t}");
    for uav in ["uav0", "uav1", "uav2"] {
        assert!(dir.path().join("demo").join(uav).join("map.png").exists(), "{uav}");
        assert!(t.contains(&format!("== {uav}")), "{t}");
    }
    // The console's maps of the three cities flown, each with its bounds.
    let maps: Vec<_> =
        std::fs::read_dir(dir.path().join("demo/maps")).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(maps.len(), 6, "{maps:?}");
    // Every flight was recorded, and re-planning one reproduces each of its decisions.
    let recording = dir.path().join("demo/recordings/uav0-demo-0.mcap");
    let file = recording.display().to_string();
    let o = dreamfly(&["replay", &file, "--model", &model, "--router", &router], dir.path());
    let t = text(&o);
    assert!(o.status.success() && t.contains("decisions identical"), "{t}");
    for uav in ["uav1-demo-1", "uav2-demo-2"] {
        assert!(dir.path().join(format!("demo/recordings/{uav}.mcap")).exists(), "{uav}");
    }
    // A cloud with another step limit decides otherwise from there on, and the replay says where.
    let o = dreamfly(&["replay", &file, "--model", &model, "--router", &router, "--max-steps", "5"], dir.path());
    let t = text(&o);
    assert!(
        !o.status.success() && t.contains("step   5: recorded") && t.contains("StepLimit") && t.contains("differ"),
        "{t}"
    );
    // A file that is not a recording: a clear error.
    let random = dir.path().join("not-mcap");
    std::fs::write(&random, b"hello").unwrap();
    let o = dreamfly(&["replay", &random.display().to_string(), "--model", &model, "--router", &router], dir.path());
    assert!(!o.status.success() && text(&o).contains("not an MCAP file"), "{}", text(&o));
}

#[test]
fn bench_policy_times_a_decision_and_the_batches_its_split_can_fill() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("tiny.toml"), TINY).unwrap();
    let o = dreamfly(&["datagen", "--config", "tiny.toml", "--out", "data"], dir.path());
    assert!(o.status.success(), "{}", text(&o));
    let models = [
        "--model",
        &repo("models/policy"),
        "--router",
        &repo("models/router"),
        "--text-encoder",
        &repo("models/text-encoder"),
    ];
    let o = dreamfly(
        &[&["bench-policy", "--data", "data", "--split", "calibration", "--decisions", "20"][..], &models].concat(),
        dir.path(),
    );
    let t = text(&o);
    assert!(o.status.success() && t.contains("one decision at batch 1") && t.contains("20 decisions"), "{t}");
    // A tiny split has a few episodes: batches 1 and 4 are timed, the larger ones say why not.
    let row = |b: &str| t.lines().find(|l| l.starts_with(&format!("| {b} |"))).unwrap_or_default().to_string();
    for b in ["1", "4"] {
        let cells: Vec<f64> = row(b).split('|').filter_map(|c| c.trim().parse().ok()).collect();
        assert!(cells.len() == 6 && cells[1..].iter().all(|ms| *ms > 0.0), "batch {b}: {}", row(b));
    }
    assert!(row("64").contains("the split has"), "{t}");
}

#[test]
fn policy_trains_litestop_calibrates_and_eval_prints_the_tables() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("tiny.toml"), TINY).unwrap();
    let router = repo("models/router");
    let o = dreamfly(&["datagen", "--config", "tiny.toml", "--out", "data"], dir.path());
    assert!(o.status.success(), "{}", text(&o));
    let o = dreamfly(&["lab", "train", "policy", "--preset", "tiny", "--router", &router, "--out", "p"], dir.path());
    let t = text(&o);
    assert!(o.status.success() && t.contains("policy trained to step 20"), "{t}");
    for f in ["policy.safetensors", "policy.json", "policy_loss.png"] {
        assert!(dir.path().join("p").join(f).exists(), "{f}");
    }
    // The same seed trains the same bits: fresh weights and batches both come from it.
    let again = ["lab", "train", "policy", "--preset", "tiny", "--router", &router, "--out", "p-again"];
    let o = dreamfly(&again, dir.path());
    assert!(o.status.success(), "{}", text(&o));
    let weights = |run: &str| std::fs::read(dir.path().join(run).join("policy.safetensors")).unwrap();
    assert!(weights("p") == weights("p-again"), "two runs of one seed trained different weights");
    let o = dreamfly(&[&again[..8], &["p-seed3", "--seed", "3"]].concat(), dir.path());
    assert!(o.status.success(), "{}", text(&o));
    assert!(weights("p") != weights("p-seed3"), "--seed 3 trained the same weights as the preset's seed");
    let o = dreamfly(&[&again[..8], &["p-seed3", "--resume"]].concat(), dir.path());
    assert!(!o.status.success() && text(&o).contains("trained with seed 3"), "{}", text(&o));
    // Resuming a finished run trains nothing more and keeps the step.
    let o = dreamfly(
        &["lab", "train", "policy", "--preset", "tiny", "--router", &router, "--out", "p", "--resume"],
        dir.path(),
    );
    assert!(o.status.success() && text(&o).contains("step 20"), "{}", text(&o));
    // The teacher-forced fit: a row per split with the episodes asked for, recall per action.
    let o = dreamfly(
        &["lab", "fit", "--router", &router, "--policy", "p", "--splits", "train,calibration", "--episodes", "3"],
        dir.path(),
    );
    let t = text(&o);
    assert!(o.status.success() && t.contains("| p | train | 3 |") && t.contains("| p | calibration | 3 |"), "{t}");
    assert!(t.contains("p / train, arg-max recall by expert action: ") && t.contains("stop "), "{t}");
    let o = dreamfly(&["lab", "fit", "--router", &router, "--policy", "nowhere"], dir.path());
    assert!(!o.status.success() && text(&o).contains("nowhere"), "{}", text(&o));
    let o = dreamfly(
        &["lab", "train", "litestop", "--preset", "tiny", "--router", &router, "--model", "p", "--parallel", "4"],
        dir.path(),
    );
    let t = text(&o);
    assert!(o.status.success() && t.contains("η 0.50") && t.contains("η 0.80") && t.contains("chose η"), "{t}");
    // DAgger: the policy flies train episodes, the expert labels every state it reached, and a
    // fine-tune from its weights (and LiteStop) learns from them beside the expert data.
    let o = dreamfly(
        &["lab", "dagger", "--router", &router, "--policy", "p", "--episodes", "4", "--out", "dg.json"],
        dir.path(),
    );
    let t = text(&o);
    assert!(o.status.success() && t.contains("corrected steps -> dg.json") && t.contains("labelled"), "{t}");
    let fine_tune =
        ["lab", "train", "policy", "--preset", "tiny", "--router", &router, "--init", "p", "--dagger", "dg.json"];
    let o = dreamfly(&[&fine_tune[..], &["--out", "p2", "--lr", "3e-4"]].concat(), dir.path());
    let t = text(&o);
    assert!(o.status.success() && t.contains("corrected steps from dg.json") && t.contains("step 20"), "{t}");
    // The fine-tune records what it started from; its own step counts this run only.
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("p2/policy.json")).unwrap()).unwrap();
    assert_eq!((meta["step"].as_u64(), meta["parent"]["dir"].as_str()), (Some(20), Some("p")), "{meta}");
    assert_eq!(meta["parent"]["step"].as_u64(), Some(20), "{meta}");
    let o = dreamfly(
        &[
            "lab", "train", "litestop", "--preset", "tiny", "--router", &router, "--model", "p2", "--dagger",
            "dg.json", "--seed", "5",
        ],
        dir.path(),
    );
    assert!(o.status.success() && text(&o).contains("chose η"), "{}", text(&o));
    let head: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("p2/litestop.json")).unwrap()).unwrap();
    assert_eq!(head["seed"].as_u64(), Some(5), "the head records the seed it was trained with: {head}");
    let o = dreamfly(&["lab", "dagger", "--router", &router, "--policy", "p", "--split", "test_seen"], dir.path());
    assert!(!o.status.success() && text(&o).contains("split test_seen: training data never"), "{}", text(&o));
    // Further expert splits are learned from beside train; a split that chooses is refused.
    let o = dreamfly(&[&fine_tune[..9], &["--split", "train_more", "--out", "p5"]].concat(), dir.path());
    let t = text(&o);
    assert!(o.status.success() && t.contains("expert steps from split train_more"), "{t}");
    let o = dreamfly(&[&fine_tune[..9], &["--split", "calibration", "--out", "p6"]].concat(), dir.path());
    assert!(!o.status.success() && text(&o).contains("split calibration: training data never"), "{}", text(&o));
    let twice = ["--split", "train_more", "--split", "train_more", "--out", "p7"];
    let o = dreamfly(&[&fine_tune[..9], &twice[..]].concat(), dir.path());
    assert!(!o.status.success() && text(&o).contains("--split train_more is given twice"), "{}", text(&o));
    std::fs::write(dir.path().join("bad.json"), "{\"policy\": 1}").unwrap();
    let o = dreamfly(&[&fine_tune[..7], &["--init", "p", "--dagger", "bad.json", "--out", "p4"]].concat(), dir.path());
    assert!(!o.status.success() && text(&o).contains("bad.json: not a corrected set"), "{}", text(&o));
    let o = dreamfly(&["lab", "train", "seq2seq", "--preset", "tiny", "--router", &router, "--out", "s"], dir.path());
    let t = text(&o);
    assert!(o.status.success() && t.contains("seq2seq trained to step 10"), "{t}");
    for f in ["seq2seq.safetensors", "seq2seq.json", "seq2seq_loss.png"] {
        assert!(dir.path().join("s").join(f).exists(), "{f}");
    }
    let o = dreamfly(
        &[
            "lab",
            "eval",
            "--router",
            &router,
            "--splits",
            "calibration",
            "--method",
            "random=random",
            "--method",
            "tiny=p",
            "--method",
            "tiny-nols=p:no-litestop",
            "--method",
            "seq2seq=s",
            "--method",
            "text=text-follower",
            "--figures",
            "fig",
        ],
        dir.path(),
    );
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("| random | calibration | 6 |") && t.contains("| tiny-nols | calibration |"), "{t}");
    assert!(t.contains("| seq2seq | calibration | 6 |") && t.contains("| text | calibration | 6 |"), "{t}");
    // The text follower reads every train instruction of the generator into its legs, and
    // every method's flights are compared with the expert's legs.
    let read = t.lines().find(|l| l.starts_with("text-follower: ")).unwrap_or_default();
    let counts: Vec<&str> = read.split_whitespace().filter(|w| w.parse::<u32>().is_ok()).collect();
    assert!(counts.len() == 4 && counts[0] == counts[1] && counts[0] != "0", "{t}");
    let legs_row = t.lines().any(|l| l.starts_with("| tiny | calibration |") && l.contains(" of "));
    assert!(t.contains("expert legs followed before the first difference") && legs_row, "{t}");
    assert!(dir.path().join("fig/sr_by_distance_calibration.png").exists());
    assert!(dir.path().join("fig/baselines_by_start_calibration.png").exists());
    // A bad method spec is a clear error.
    let o = dreamfly(&["lab", "eval", "--router", &router, "--method", "x=p:fast"], dir.path());
    assert!(!o.status.success() && text(&o).contains("fast"), "{}", text(&o));
}

#[test]
fn the_reader_pretrains_on_whole_routes_and_a_policy_in_its_layout_starts_from_it() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("tiny.toml"), TINY).unwrap();
    let router = repo("models/router");
    let o = dreamfly(&["datagen", "--config", "tiny.toml", "--out", "data"], dir.path());
    assert!(o.status.success(), "{}", text(&o));
    let reader = ["lab", "train", "reader", "--preset", "tiny", "--router", &router, "--held-out", "calibration"];
    let o = dreamfly(&[&reader[..], &["--split", "train_more", "--out", "r"]].concat(), dir.path());
    let t = text(&o);
    assert!(o.status.success() && t.contains("reader trained to step 20 on 6 routes"), "{t}");
    assert!(t.contains("calibration (6 routes, ") && t.contains("next action right"), "{t}");
    for f in ["policy.safetensors", "policy.json", "reader_loss.png"] {
        assert!(dir.path().join("r").join(f).exists(), "{f}");
    }
    // A route file of another dataset is read beside the splits; one given twice is refused.
    let more = ["--routes", "data/train_more.json"];
    let o = dreamfly(&[&reader[..], &more[..], &more[..], &["--out", "r2"]].concat(), dir.path());
    assert!(!o.status.success() && text(&o).contains("data/train_more.json is given twice"), "{}", text(&o));
    let o = dreamfly(&[&reader[..], &["--split", "validation", "--out", "r3"]].concat(), dir.path());
    assert!(!o.status.success() && text(&o).contains("split validation: training data never"), "{}", text(&o));
    // The policy fine-tunes from it, rehearsing whole routes so that the reading is kept.
    let policy = ["lab", "train", "policy", "--preset", "tiny", "--router", &router, "--init", "r"];
    let rehearse = ["--rehearse", "2", "--split", "train_more", "--out", "p"];
    let o = dreamfly(&[&policy[..], &rehearse[..]].concat(), dir.path());
    let t = text(&o);
    assert!(o.status.success() && t.contains("policy trained to step 20"), "{t}");
    assert!(t.contains("4 routes from data/train.json") && t.contains("2 routes from data/train_more.json"), "{t}");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("p/policy.json")).unwrap()).unwrap();
    assert_eq!(meta["train"]["rehearse"].as_u64(), Some(2), "{meta}");
    // It flies: the planner lays out its executed actions after [ASSIST] as it was trained.
    let o = dreamfly(
        &[
            "lab",
            "eval",
            "--router",
            &router,
            "--method",
            "reader=p:no-litestop",
            "--splits",
            "calibration",
            "--episodes",
            "2",
        ],
        dir.path(),
    );
    let t = text(&o);
    assert!(o.status.success() && t.contains("reader"), "{t}");
}

#[test]
fn router_trains_and_memory_commands_run() {
    let dir = tempfile::tempdir().unwrap();
    let o = dreamfly(&["lab", "train", "router", "--preset", "tiny", "--out", "router"], dir.path());
    let t = text(&o);
    assert!(o.status.success() && t.contains("AUC"), "{t}");
    for f in ["router.safetensors", "router.json", "vocab.json"] {
        assert!(dir.path().join("router").join(f).exists(), "{f}");
    }
    let o = dreamfly(&["lab", "memory", "bench", "--router", "router", "--routes-per-env", "1"], dir.path());
    let t = text(&o);
    assert!(o.status.success() && t.contains("median") && t.contains("p99"), "{t}");
    let o = dreamfly(&["lab", "memory", "eval", "--router", "router", "--routes-per-env", "1"], dir.path());
    assert!(o.status.success() && text(&o).contains("valid slot"), "{}", text(&o));
    // A missing or corrupt checkpoint says which file and how to make one.
    std::fs::create_dir_all(dir.path().join("empty")).unwrap();
    let o = dreamfly(&["lab", "memory", "bench", "--router", "empty"], dir.path());
    let t = text(&o);
    assert!(!o.status.success() && t.contains("router.json") && t.contains("dreamfly lab train router"), "{t}");
}

#[test]
fn shipped_router_loads_and_the_memory_keeps_landmarks() {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/router");
    let dir = tempfile::tempdir().unwrap();
    let o =
        dreamfly(&["lab", "memory", "eval", "--router", models.to_str().unwrap(), "--routes-per-env", "2"], dir.path());
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("goal landmark in a valid slot"), "{t}");
}

#[test]
fn bench_fleet_flies_a_small_fleet_and_refuses_bad_arguments() {
    let dir = tempfile::tempdir().unwrap();
    let (model, router, port) = (repo("models/policy"), repo("models/router"), free_port());
    let base = ["bench-fleet", "--model", &model, "--router", &router, "--port", &port, "--seconds", "1"];
    let o = dreamfly(&[&base[..], &["--uavs", "2", "--batching", "off", "--rate-hz", "2"]].concat(), dir.path());
    let t = text(&o);
    assert!(o.status.success() && t.contains("| 2 | off |"), "{t}");
    let o = dreamfly(&[&base[..], &["--edge-nice", "25"]].concat(), dir.path());
    assert!(!o.status.success() && text(&o).contains("--edge-nice 0 to 19"), "{}", text(&o));
    // Two cloud processes sharing the fleet, one killed mid-window: no UAV misses a plan.
    let o = dreamfly(
        &[&base[..], &["--uavs", "4", "--rate-hz", "2", "--clouds", "2", "--kill-at", "0.5"]].concat(),
        dir.path(),
    );
    let t = text(&o);
    assert!(o.status.success() && t.contains("killed cloud instance 0 at 0.5 s"), "{t}");
    assert!(t.contains("cloud instance 0: killed in the window") && t.contains("cloud instance 1: "), "{t}");
    let row = t.lines().find(|l| l.starts_with("| 4 | off |")).unwrap_or_else(|| panic!("{t}"));
    assert_eq!(row.split('|').nth(7).map(str::trim), Some("0"), "no hover fallback: {row}");
    let o = dreamfly(&[&base[..], &["--kill-at", "1"]].concat(), dir.path());
    assert!(!o.status.success() && text(&o).contains("need --clouds"), "{}", text(&o));
}

#[test]
fn bench_zenoh_reports_the_added_latency() {
    let port = free_port();
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/router");
    let dir = tempfile::tempdir().unwrap();
    let o = dreamfly(
        &["bench-zenoh", "--requests", "10", "--port", &port, "--router", models.to_str().unwrap()],
        dir.path(),
    );
    let t = text(&o);
    assert!(o.status.success() && t.contains("added by zenoh: median"), "{t}");
}

/// `mavlink-preflight --config`: the edge config's `[mavlink]` table flies the check — here
/// against `dreamfly sim-vehicle` as PX4, with a parameter set at connect and confirmed; an
/// unknown parameter fails the check before anything flies, naming it.
#[test]
fn mavlink_preflight_flies_as_an_edge_config_says_and_sets_its_parameters() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let mut vehicle = Command::new(env!("CARGO_BIN_EXE_dreamfly"))
        .args(["sim-vehicle", "--firmware", "px4", "--speed", "10", "--url", &format!("udpin:127.0.0.1:{port}")])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("start sim-vehicle");
    let config = |params: &str| {
        let path = dir.path().join("edge.toml");
        let text = format!(
            "[mavlink]\nurl = \"udpout:127.0.0.1:{port}\"\nfirmware = \"px4\"\ntakeoff_alt_m = 5.0\n\
             city_origin = [0.0, 0.0, 0.0]\nyaw_tolerance_deg = 1.0\nmove_timeout_s = 20.0\n\
             link_timeout_s = 3.0\nack_timeout_s = 0.5\n\n[mavlink.params]\n{params}\n"
        );
        std::fs::write(&path, text).unwrap();
        path.display().to_string()
    };
    let cfg = config("COM_OF_LOSS_T = 2.5");
    let o = dreamfly(
        &["mavlink-preflight", "--config", &cfg, "--actions", "forward_3m,left", "--hover-s", "1"],
        dir.path(),
    );
    let t = text(&o);
    assert!(o.status.success() && t.contains("preflight passed"), "{t}");
    assert!(t.contains("parameter COM_OF_LOSS_T: 1 -> 2.5"), "the set is logged: {t}");
    assert!(t.contains("connecting to udpout:127.0.0.1:"), "the config's URL: {t}");
    let cfg = config("NO_SUCH_PARAM = 1");
    let o = dreamfly(&["mavlink-preflight", "--config", &cfg], dir.path());
    let t = text(&o);
    assert!(!o.status.success() && t.contains("NO_SUCH_PARAM") && !t.contains("airborne"), "{t}");
    let _ = vehicle.kill();
    let _ = vehicle.wait();
}
