//! The user docs name only files that exist, and docs/results.md stays a page a user can read.
//!
//! Scans README.md, models/README.md and docs/**/*.md (not docs/lab/notebook.md, which is
//! history and names files as they were) for markdown links to local files (and, for links into
//! a markdown file, the heading their `#anchor` names) and for backticked repo-relative paths:
//! a code span that starts with a top-level folder of the repository and holds no space, `<`,
//! `*` or `{` (those are commands, placeholders and globs). Fenced code blocks are skipped.

use std::collections::HashSet;
use std::fs;
use std::path::{Component, Path, PathBuf};

/// The repository's top-level folders a backticked path may start with.
const TOP: &[&str] = &[
    "proto/", "sim/", "edge/", "cloud/", "lab/", "console/", "config/", "models/", "docs/", "tests/", "tools/", "src/",
];

/// The row marks of the old lab-notebook tables, which docs/results.md must not use.
const GLYPHS: &[char] = &['✪', '❖', '★', '✧', '◇', '▲', '⊙', '†', '‡', '§', '¶', '◊', '✦', '◆', '▼'];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Repo-relative paths of the user docs, sorted.
fn user_docs() -> Vec<String> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        let Ok(entries) = fs::read_dir(dir) else { return };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, out);
            } else if p.extension().is_some_and(|x| x == "md") {
                out.push(p);
            }
        }
    }
    let root = root();
    let mut found = Vec::new();
    walk(&root.join("docs"), &mut found);
    let mut docs: Vec<String> = found
        .iter()
        .map(|p| p.strip_prefix(&root).unwrap().to_string_lossy().replace('\\', "/"))
        .filter(|p| p != "docs/lab/notebook.md")
        .collect();
    docs.push("README.md".into());
    docs.push("models/README.md".into());
    docs.sort();
    docs
}

/// `a/b/../c` → `a/c`, without touching the file system.
fn normalize(p: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::ParentDir => {
                out.pop();
            }
            Component::CurDir => {}
            c => out.push(c),
        }
    }
    out
}

fn is_fence(line: &str) -> bool {
    line.trim_start().starts_with("```")
}

/// GitHub's anchor for a heading: lower case, letters, digits, `-` and `_` kept, spaces to `-`.
fn slug(heading: &str) -> String {
    let mut s = String::new();
    for c in heading.trim().chars().flat_map(char::to_lowercase) {
        if c.is_alphanumeric() || c == '-' || c == '_' {
            s.push(c);
        } else if c == ' ' {
            s.push('-');
        }
    }
    s
}

/// The anchors of a markdown file's headings (a repeated heading gets `-1`, `-2`, … as on GitHub).
fn anchors(text: &str) -> HashSet<String> {
    let mut seen = std::collections::HashMap::<String, usize>::new();
    let mut out = HashSet::new();
    let mut fence = false;
    for line in text.lines() {
        if is_fence(line) {
            fence = !fence;
            continue;
        }
        if fence {
            continue;
        }
        let hashes = line.chars().take_while(|&c| c == '#').count();
        if (1..=6).contains(&hashes) && line[hashes..].starts_with(' ') {
            let s = slug(&line[hashes + 1..]);
            let n = seen.entry(s.clone()).or_insert(0);
            out.insert(if *n == 0 { s.clone() } else { format!("{s}-{n}") });
            *n += 1;
        }
    }
    out
}

/// The targets of the markdown links and images on one line: `[text](target)` or
/// `[text](target "title")`.
fn link_targets(line: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = line;
    while let Some(i) = rest.find("](") {
        rest = &rest[i + 2..];
        let end = rest.find(|c: char| c == ')' || c.is_whitespace()).unwrap_or(rest.len());
        let target = &rest[..end];
        let after = &rest[end..];
        let closed = after.starts_with(')')
            || (after.starts_with(char::is_whitespace) && after.trim_start().starts_with('"') && after.contains(')'));
        if closed && !target.is_empty() {
            out.push(target.to_string());
        }
    }
    out
}

/// `http:`, `https:`, `mailto:` and the like: not a local file.
fn has_scheme(target: &str) -> bool {
    let letters = target.chars().take_while(|c| c.is_ascii_lowercase()).count();
    letters > 0 && target[letters..].starts_with(':')
}

/// Whether a code span is a repo-relative path, and which file it names.
fn span_path(span: &str) -> Option<&str> {
    let tok = span.trim();
    if !TOP.iter().any(|t| tok.starts_with(t)) || tok.contains([' ', '\n', '\t', '<', '*', '{']) {
        return None;
    }
    // `models/policy:cached-context` names `models/policy`.
    let path = tok.split(':').next().unwrap();
    Some(path.trim_end_matches(['.', ',', ';']))
}

/// A finished code span that names a repo-relative path which does not exist is a problem.
fn check_span(root: &Path, doc: &str, line: usize, span: &str, problems: &mut Vec<String>) {
    if let Some(path) = span_path(span)
        && !root.join(path).exists()
    {
        problems.push(format!("{doc}:{line}: path `{}` does not exist", span.trim()));
    }
}

/// Every problem in one doc, as `file:line: what`.
fn check_doc(doc: &str, problems: &mut Vec<String>) {
    let root = root();
    let text = fs::read_to_string(root.join(doc)).unwrap_or_else(|e| panic!("{doc}: {e}"));
    let dir = Path::new(doc).parent().unwrap_or(Path::new(""));
    let mut fence = false;
    // An open code span: the line it started on and its text so far. Spans may wrap lines
    // within a paragraph, never past a blank line.
    let mut span: Option<(usize, String)> = None;
    for (i, line) in text.lines().enumerate() {
        let n = i + 1;
        if is_fence(line) {
            fence = !fence;
            span = None;
            continue;
        }
        if fence {
            continue;
        }
        if line.trim().is_empty() {
            span = None;
            continue;
        }
        for target in link_targets(line) {
            if has_scheme(&target) {
                continue;
            }
            let (path, anchor) = match target.split_once('#') {
                Some((p, a)) => (p, Some(a)),
                None => (target.as_str(), None),
            };
            let file = if path.is_empty() { PathBuf::from(doc) } else { normalize(&dir.join(path)) };
            let full = root.join(&file);
            if !full.exists() {
                problems.push(format!("{doc}:{n}: link {target}: no {}", file.display()));
            } else if let Some(anchor) = anchor
                && file.extension().is_some_and(|x| x == "md")
                && !anchors(&fs::read_to_string(&full).unwrap_or_default()).contains(anchor)
            {
                problems.push(format!("{doc}:{n}: link {target}: no heading #{anchor} in {}", file.display()));
            }
        }
        for (k, part) in line.split('`').enumerate() {
            if k > 0 {
                // A backtick before this part opens or closes a span.
                match span.take() {
                    None => span = Some((n, String::new())),
                    Some((start, s)) => check_span(&root, doc, start, &s, problems),
                }
            }
            if let Some((_, s)) = span.as_mut() {
                s.push_str(part);
            }
        }
        if let Some((_, s)) = span.as_mut() {
            s.push('\n');
        }
    }
}

#[test]
fn user_docs_name_only_files_that_exist() {
    let mut problems = Vec::new();
    for doc in user_docs() {
        check_doc(&doc, &mut problems);
    }
    assert!(
        problems.is_empty(),
        "{} link(s) or path(s) in the docs name nothing:\n{}",
        problems.len(),
        problems.join("\n")
    );
}

/// `20dd-dd-dd` anywhere in the line.
fn has_date(line: &str) -> bool {
    let b = line.as_bytes();
    let d = |i: usize| b.get(i).is_some_and(u8::is_ascii_digit);
    (0..b.len()).any(|i| {
        b[i..].starts_with(b"20")
            && d(i + 2)
            && d(i + 3)
            && b.get(i + 4) == Some(&b'-')
            && d(i + 5)
            && d(i + 6)
            && b.get(i + 7) == Some(&b'-')
            && d(i + 8)
            && d(i + 9)
    })
}

#[test]
fn results_page_is_short_and_names_rows_in_words() {
    let text = fs::read_to_string(root().join("docs/results.md")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert!(lines.len() <= 250, "docs/results.md has {} lines, more than 250", lines.len());
    let mut problems = Vec::new();
    for (i, line) in lines.iter().enumerate() {
        for g in GLYPHS.iter().filter(|g| line.contains(**g)) {
            problems.push(format!("docs/results.md:{}: glyph {g}", i + 1));
        }
        if has_date(line) {
            problems.push(format!("docs/results.md:{}: a dated line (history goes to docs/lab/notebook.md)", i + 1));
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

#[test]
fn the_checks_catch_what_they_should() {
    assert_eq!(
        slug("Table 1: navigation (100 episodes per test split)"),
        "table-1-navigation-100-episodes-per-test-split"
    );
    assert_eq!(slug("Metrics (`sim/src/metrics.rs`)"), "metrics-simsrcmetricsrs");
    assert_eq!(link_targets("see [a](b.md#c) and ![i](img/x.png \"t\") [n](x"), ["b.md#c", "img/x.png"]);
    assert!(has_scheme("https://example.org") && !has_scheme("docs/x.md"));
    assert_eq!(span_path("models/policy:cached-context"), Some("models/policy"));
    assert_eq!(span_path("cloud/src/policy/model.rs"), Some("cloud/src/policy/model.rs"));
    assert_eq!(span_path("lab eval --method x"), None);
    assert_eq!(span_path("cloud/src/policy/{train,reader}.rs"), None);
    assert_eq!(span_path("models/policy/litestop.*"), None);
    assert_eq!(span_path("data/train_more.json"), None);
    assert!(has_date("on 2026-12-18 at noon") && !has_date("SR 40 % / 51 %"));
    let a = anchors("# A\n## B c\n```\n# not\n```\n## B c\n");
    assert!(a.contains("a") && a.contains("b-c") && a.contains("b-c-1") && !a.contains("not"));
}
