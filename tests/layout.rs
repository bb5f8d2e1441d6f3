//! The layout the crates promise (DESIGN §2): the cloud serves and never trains, and no two
//! files of a crate import each other, directly or round a longer circle.
//!
//! `cargo test --test layout` is the check; it reads the sources and manifests, so it needs
//! no build of what it checks.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

/// The `[dependencies]` names of a crate's manifest (not its dev-dependencies).
fn dependencies(manifest: &Path) -> BTreeSet<String> {
    let text = std::fs::read_to_string(manifest).unwrap();
    let mut deps = BTreeSet::new();
    let mut inside = false;
    for line in text.lines().map(str::trim) {
        if line.starts_with('[') {
            inside = line == "[dependencies]";
        } else if inside && let Some((name, _)) = line.split_once('=') {
            deps.insert(name.trim().split('.').next().unwrap_or("").to_string());
        }
    }
    deps
}

#[test]
fn the_cloud_depends_on_nothing_only_training_needs() {
    let cloud = dependencies(&root().join("cloud/Cargo.toml"));
    for lab_only in ["dreamfly-lab", "dreamfly-edge", "plotters", "indicatif", "clap", "rand_distr"] {
        assert!(!cloud.contains(lab_only), "cloud depends on {lab_only}, which only the lab needs");
    }
    let lab = dependencies(&root().join("lab/Cargo.toml"));
    assert!(lab.contains("dreamfly-cloud") && lab.contains("dreamfly-edge"), "{lab:?}");
    for product in ["cloud", "edge", "console", "proto", "sim"] {
        let deps = dependencies(&root().join(product).join("Cargo.toml"));
        assert!(!deps.contains("dreamfly-lab"), "{product} depends on the lab");
    }
}

#[test]
fn the_cloud_holds_no_training_code() {
    let mut files = Vec::new();
    rust_files(&root().join("cloud/src"), &mut files);
    for f in files {
        let code = without_tests_and_comments(&std::fs::read_to_string(&f).unwrap());
        for trainer in ["AdamW", "backward_step", "Optimizer", "fn train"] {
            assert!(!code.contains(trainer), "{} has training code ({trainer})", f.display());
        }
    }
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The file's code before its `#[cfg(test)]` module (tests close every file), comments removed.
fn without_tests_and_comments(text: &str) -> String {
    let code = ["#[cfg(test)]\nmod tests", "#[cfg(test)]\npub(crate) mod tests"]
        .iter()
        .fold(text, |code, start| code.split(start).next().unwrap_or(code));
    code.lines().map(|l| l.split("//").next().unwrap_or("")).collect::<Vec<_>>().join("\n")
}

/// A file's module path in its crate: `src/train/policy.rs` → ["train", "policy"].
fn module_of(src: &Path, file: &Path) -> Vec<String> {
    let rel = file.strip_prefix(src).unwrap().with_extension("");
    let mut parts: Vec<String> = rel.iter().map(|p| p.to_string_lossy().into_owned()).collect();
    if matches!(parts.last().map(String::as_str), Some("mod" | "lib" | "main")) {
        parts.pop();
    }
    parts
}

/// The modules a file imports from its own crate: each `crate::…`, `super::…` path resolved
/// to the longest module that exists. Declarations (`mod x;`, `pub use x::…` re-exports in a
/// folder's mod.rs or the crate root) are not imports of the declaring file.
fn imports(module: &[String], is_folder: bool, code: &str, modules: &BTreeSet<Vec<String>>) -> BTreeSet<Vec<String>> {
    let mut out = BTreeSet::new();
    for line in code.lines() {
        let t = line.trim();
        if t.starts_with("mod ") || t.starts_with("pub mod ") || (is_folder && t.starts_with("pub use ")) {
            continue;
        }
        for (start, _) in line.match_indices("crate::").chain(line.match_indices("super::")) {
            let preceded = line[..start].chars().last().is_some_and(|c| c.is_alphanumeric() || c == '_');
            if preceded {
                continue;
            }
            let rest = &line[start..];
            let path: Vec<&str> = rest
                .split(|c: char| !(c.is_alphanumeric() || c == '_' || c == ':'))
                .next()
                .unwrap_or("")
                .split("::")
                .filter(|s| !s.is_empty())
                .collect();
            let mut base: Vec<String> = if path[0] == "crate" {
                Vec::new()
            } else {
                // Each `super` is one module up, from a file or a folder's mod.rs alike.
                let mut m = module.to_vec();
                let ups = path.iter().take_while(|p| **p == "super").count();
                m.truncate(m.len().saturating_sub(ups));
                m
            };
            for seg in path.iter().skip_while(|p| **p == "crate" || **p == "super") {
                let mut next = base.clone();
                next.push(seg.to_string());
                if !modules.contains(&next) {
                    break;
                }
                base = next;
            }
            if base != module && !base.is_empty() {
                out.insert(base);
            }
        }
    }
    out
}

/// Every cycle of file imports in a crate's `src`, each as its modules in order.
fn cycles(src: &Path) -> Vec<Vec<String>> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let modules: BTreeSet<Vec<String>> = files.iter().map(|f| module_of(src, f)).collect();
    let mut graph: BTreeMap<Vec<String>, BTreeSet<Vec<String>>> = BTreeMap::new();
    for f in &files {
        let m = module_of(src, f);
        let is_folder = f.file_name().is_some_and(|n| n == "mod.rs" || n == "lib.rs" || n == "main.rs");
        let code = without_tests_and_comments(&std::fs::read_to_string(f).unwrap());
        graph.insert(m.clone(), imports(&m, is_folder, &code, &modules));
    }
    // Depth-first search; a back edge closes a cycle.
    let mut found = Vec::new();
    let mut state: BTreeMap<Vec<String>, u8> = BTreeMap::new();
    fn visit(
        m: &Vec<String>,
        graph: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>,
        state: &mut BTreeMap<Vec<String>, u8>,
        stack: &mut Vec<Vec<String>>,
        found: &mut Vec<Vec<String>>,
    ) {
        state.insert(m.clone(), 1);
        stack.push(m.clone());
        for n in graph.get(m).into_iter().flatten() {
            match state.get(n).copied().unwrap_or(0) {
                0 => visit(n, graph, state, stack, found),
                1 => {
                    let from = stack.iter().position(|s| s == n).unwrap_or(0);
                    found.push(stack[from..].iter().map(|s| s.join("::")).collect());
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(m.clone(), 2);
    }
    for m in graph.keys() {
        if state.get(m).copied().unwrap_or(0) == 0 {
            visit(m, &graph, &mut state, &mut Vec::new(), &mut found);
        }
    }
    found
}

#[test]
fn no_two_files_of_a_crate_import_each_other() {
    let mut all = Vec::new();
    for krate in ["proto", "sim", "edge", "cloud", "console", "lab", "."] {
        let src = root().join(krate).join("src");
        for c in cycles(&src) {
            all.push(format!("{krate}: {}", c.join(" → ")));
        }
    }
    assert!(all.is_empty(), "import circles:\n{}", all.join("\n"));
}

#[test]
fn the_circle_check_finds_a_circle() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path();
    std::fs::write(src.join("lib.rs"), "pub mod a;\npub mod b;\n").unwrap();
    std::fs::write(src.join("a.rs"), "use crate::b::B;\npub struct A;\n").unwrap();
    std::fs::write(src.join("b.rs"), "use super::a::A;\npub struct B;\n").unwrap();
    assert_eq!(cycles(src), vec![vec!["a".to_string(), "b".to_string()]]);
    std::fs::write(src.join("b.rs"), "pub struct B;\n").unwrap();
    assert!(cycles(src).is_empty());
}
