//! A recipe trains the same bits as its stages typed by hand: a short run of
//! config/recipes/shipped.toml (tiny sizes, every stage's steps and episodes divided by 200)
//! against the same seven `dreamfly lab` commands.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn dreamfly(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dreamfly")).args(args).current_dir(cwd).output().unwrap()
}

fn ok(o: Output) -> String {
    let t = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{t}");
    t
}

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

/// The end-to-end tests' tiny benchmark (train, train_more, validation, calibration).
const DATA: &str = include_str!("fixtures/datagen-tiny.toml");

const READER_DATA: &str = r#"
[[split]]
name = "train_big"
routes_per_env = 3
route_seed = 11
envs = [{ style = "bigcity", seeds = [0] }]
"#;

#[test]
fn a_short_run_of_the_shipped_recipe_trains_the_bits_of_its_commands() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("data.toml"), DATA).unwrap();
    std::fs::write(d.join("reader.toml"), READER_DATA).unwrap();
    ok(dreamfly(&["datagen", "--config", "data.toml", "--out", "data"], d));
    ok(dreamfly(&["datagen", "--config", "reader.toml", "--out", "data-reader"], d));
    std::fs::create_dir_all(d.join("models/router")).unwrap();
    for f in ["router.json", "router.safetensors", "vocab.json"] {
        std::fs::copy(repo("models/router").join(f), d.join("models/router").join(f)).unwrap();
    }
    let recipe = repo("config/recipes/shipped.toml");
    let recipe = recipe.to_str().unwrap();
    let t = ok(dreamfly(
        &["lab", "train", "--recipe", recipe, "--preset", "tiny", "--shorten", "200", "--out", "by-recipe"],
        d,
    ));
    assert!(t.contains("stage 7/7: dreamfly lab train litestop"), "{t}");

    // The same stages typed by hand, into other folders.
    let on = ["--preset", "tiny", "--data", "data", "--router", "models/router"];
    let rehearse = [
        "--rehearse",
        "8",
        "--routes",
        "data/train_more.json",
        "--routes",
        "data-reader/train_big.json",
        "--lr",
        "5e-4",
    ];
    let hand: [Vec<&str>; 7] = [
        [&["lab", "train", "reader"][..], &on, &["--out", "r", "--steps", "20", "--split", "train_more"]].concat(),
        [&["lab", "train", "policy"][..], &on, &["--out", "by-hand", "--steps", "4", "--init", "r"], &rehearse]
            .concat(),
        [&["lab", "train", "policy"][..], &on, &["--out", "by-hand", "--steps", "8", "--resume"], &rehearse].concat(),
        vec!["lab", "sampler", "--model", "by-hand", "--temperature", "0.3"],
        [&["lab", "train", "litestop"][..], &on, &["--model", "by-hand"]].concat(),
        vec![
            "lab",
            "dagger",
            "--router",
            "models/router",
            "--policy",
            "by-hand",
            "--episodes",
            "5",
            "--out",
            "dg.json",
        ],
        [&["lab", "train", "litestop"][..], &on, &["--model", "by-hand", "--dagger", "dg.json"]].concat(),
    ];
    for (i, args) in hand.iter().enumerate() {
        let mut args = args.clone();
        if i == 0 {
            args.extend(["--routes", "data-reader/train_big.json"]);
        }
        ok(dreamfly(&args, d));
    }

    let bytes = |p: &str| std::fs::read(d.join(p)).unwrap_or_else(|e| panic!("{p}: {e}"));
    assert!(bytes("out/recipes/shipped/reader/policy.safetensors") == bytes("r/policy.safetensors"), "the reader");
    assert!(bytes("by-recipe/policy.safetensors") == bytes("by-hand/policy.safetensors"), "the policy");
    assert!(bytes("by-recipe/litestop.safetensors") == bytes("by-hand/litestop.safetensors"), "LiteStop");
    let json = |p: &str| -> serde_json::Value { serde_json::from_slice(&bytes(p)).unwrap() };
    let (recipe_set, hand_set) = (json("data/dagger-shipped.json"), json("dg.json"));
    assert_eq!(recipe_set["episodes"], hand_set["episodes"], "the corrected sets");
    let (policy, head) = (json("by-recipe/policy.json"), json("by-recipe/litestop.json"));
    assert_eq!(policy["sampler"]["temperature"].as_f64(), Some(0.3));
    assert_eq!(policy["step"].as_u64(), Some(8), "resumed to the second stage's steps");
    assert_eq!(policy["recipe"].as_str(), Some(recipe), "the checkpoint names its recipe");
    assert_eq!(head["recipe"].as_str(), Some(recipe));
    assert_eq!(head["threshold"], json("by-hand/litestop.json")["threshold"]);
    assert!(json("by-hand/policy.json").get("recipe").is_none(), "commands by hand name no recipe");

    // A recipe with an unknown key or no stage is refused, naming the file and the key.
    std::fs::write(d.join("bad.toml"), "about = \"x\"\nout = \"o\"\ndata = \"data\"\nrouter = \"r\"\nsteps = 3\n")
        .unwrap();
    let o = dreamfly(&["lab", "train", "--recipe", "bad.toml"], d);
    let t = format!("{}", String::from_utf8_lossy(&o.stderr));
    assert!(!o.status.success() && t.contains("bad.toml") && t.contains("steps"), "{t}");
}
