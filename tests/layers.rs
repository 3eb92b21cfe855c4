//! The module map of src/lib.rs, checked: data flows down the layers and no module uses one
//! above it. Every `crate::<module>` a file names outside its tests and comments is read off
//! the source; a reference that reaches up fails here, naming the file, the line and both layers.

use std::path::Path;

/// Top to bottom. A module may use its own layer and any below it.
const LAYERS: &[&[&str]] = &[
    &["cli", "fuzzing"],
    &["pipeline"],
    &["sink"],
    &["derive"],
    &["source"],
    &["msg"],
    &["schema"],
    &["model"],
    &["progress"],
    &["cancel"],
    &["fsx"],
    &["error"],
    // `note!` is console's macro, exported at the crate root as macros are: `crate::note!`.
    &["console", "note"],
    &["testing"],
];

fn layer(module: &str) -> Option<usize> {
    LAYERS.iter().position(|l| l.contains(&module))
}

fn rs_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            rs_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// (line, module) of every `crate::module` in `text` before its first `#[cfg(test)]`, comments
/// left out.
fn references(text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim_start().starts_with("#[cfg(test)]") {
            break;
        }
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(at) = rest.find("crate::") {
            rest = &rest[at + 7..];
            let name: String = rest
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            if !name.is_empty() {
                out.push((i + 1, name));
            }
        }
        // `use crate::{a, b}`: every name in the braces
        if let Some(at) = code.find("crate::{") {
            for part in code[at + 8..].split(['}', ','].as_ref()) {
                let name = part.trim().split("::").next().unwrap_or("").trim();
                if !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
                    out.push((i + 1, name.to_string()));
                }
            }
        }
    }
    out
}

#[test]
fn no_module_uses_a_layer_above_its_own() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rs_files(&src, &mut files);
    files.sort();
    let mut bad = Vec::new();
    let mut seen = 0;
    for f in &files {
        let rel = f.strip_prefix(&src).unwrap();
        let top = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy()
            .trim_end_matches(".rs")
            .to_string();
        let Some(mine) = layer(&top) else {
            // lib.rs and main.rs sit above every layer.
            assert!(
                ["lib", "main"].contains(&top.as_str()),
                "src/{} is in no layer of tests/layers.rs: add it where src/lib.rs's map puts it",
                rel.display()
            );
            continue;
        };
        for (line, m) in references(&std::fs::read_to_string(f).unwrap()) {
            seen += 1;
            let Some(theirs) = layer(&m) else {
                bad.push(format!(
                    "src/{}:{line}: crate::{m} is in no layer",
                    rel.display()
                ));
                continue;
            };
            if theirs < mine {
                bad.push(format!(
                    "src/{}:{line}: {top} uses crate::{m}, a layer above it",
                    rel.display()
                ));
            }
        }
    }
    assert!(
        seen > 100,
        "read only {seen} references: the scan is broken"
    );
    assert!(bad.is_empty(), "layering broken:\n{}", bad.join("\n"));
}

#[test]
fn the_scan_sees_what_it_must() {
    let text = "use crate::sink::npy;\nlet x = crate::pipeline::run(); // crate::cli in a comment\nuse crate::{model, error::Result};\n#[cfg(test)]\nuse crate::cli;";
    let names: Vec<String> = references(text).into_iter().map(|(_, m)| m).collect();
    assert_eq!(names, ["sink", "pipeline", "model", "error"]);
}

/// The module path of a source file: `src/source/calvin/tree.rs` is `source::calvin::tree`,
/// `src/source/zip/mod.rs` is `source::zip`.
fn module_of(rel: &Path) -> Vec<String> {
    let mut m: Vec<String> = rel
        .iter()
        .map(|c| c.to_string_lossy().trim_end_matches(".rs").to_string())
        .collect();
    if m.last().is_some_and(|l| l == "mod" || l == "lib") {
        m.pop();
    }
    m
}

/// The paths a `use` tree names: `a::{b, c::{d, self}}` is `a::b`, `a::c::d`, `a::c`.
fn expand_use(prefix: &[String], tree: &str, out: &mut Vec<Vec<String>>) {
    let tree = tree.trim();
    if let Some(open) = tree.find('{') {
        let mut base = prefix.to_vec();
        base.extend(
            tree[..open]
                .split("::")
                .map(str::trim)
                .filter(|s| !s.is_empty())
                .map(String::from),
        );
        let body = tree[open + 1..].trim_end();
        let body = body.strip_suffix('}').unwrap_or(body);
        let (mut depth, mut start) = (0, 0);
        for (i, c) in body.char_indices() {
            match c {
                '{' => depth += 1,
                '}' => depth -= 1,
                ',' if depth == 0 => {
                    expand_use(&base, &body[start..i], out);
                    start = i + 1;
                }
                _ => {}
            }
        }
        expand_use(&base, &body[start..], out);
        return;
    }
    let path = tree.split(" as ").next().unwrap_or("");
    let mut p = prefix.to_vec();
    for seg in path.split("::").map(str::trim) {
        match seg {
            "" | "*" | "self" => {}
            s => p.push(s.to_string()),
        }
    }
    if !p.is_empty() {
        out.push(p);
    }
}

/// Every path of the crate that `text` (the code of module `me`, before its tests) names: in
/// its `use` statements, and written out inline from `crate::` or `super::`. Relative to `me`
/// where they start with `super`, `self` or one of `me`'s child modules (`pub use tree::Tree`).
fn named_paths(text: &str, me: &[String], modules: &[Vec<String>]) -> Vec<Vec<String>> {
    let code: String = text
        .lines()
        .take_while(|l| !l.trim_start().starts_with("#[cfg(test)]"))
        .map(|l| l.split("//").next().unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n");
    let mut raw: Vec<Vec<String>> = Vec::new();
    // A `use` statement starts a line (`pub use`, `pub(crate) use` too) and may span several.
    let mut at = 0;
    for line in code.split_inclusive('\n') {
        let t = line.trim_start();
        let t = t
            .strip_prefix("pub ")
            .or_else(|| t.strip_prefix("pub(crate) "))
            .or_else(|| t.strip_prefix("pub(super) "))
            .unwrap_or(t);
        if let Some(tree) = t.strip_prefix("use ") {
            let from = at + line.len() - tree.len();
            let end = code[from..].find(';').map_or(code.len(), |e| from + e);
            expand_use(&[], &code[from..end], &mut raw);
        }
        at += line.len();
    }
    for start in ["crate::", "super::"] {
        let mut rest = code.as_str();
        while let Some(at) = rest.find(start) {
            let before = rest[..at].chars().last();
            let path: String = rest[at..]
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_' || *c == ':')
                .collect();
            rest = &rest[at + start.len()..];
            // Inside another path, or a `use` group (`super::{a, b}`, read above).
            if before.is_some_and(|c| c.is_ascii_alphanumeric() || c == '_' || c == ':')
                || path.ends_with("::")
            {
                continue;
            }
            raw.push(
                path.split("::")
                    .filter(|s| !s.is_empty())
                    .map(String::from)
                    .collect(),
            );
        }
    }
    let mut out = Vec::new();
    for p in raw {
        let mut abs: Vec<String> = Vec::new();
        let mut segs = p.iter().peekable();
        match segs.peek().map(|s| s.as_str()) {
            Some("crate") => {
                segs.next();
            }
            Some("super") | Some("self") => {
                abs = me.to_vec();
                while let Some(s) = segs.peek() {
                    match s.as_str() {
                        "super" => abs.pop(),
                        "self" => None,
                        _ => break,
                    };
                    segs.next();
                }
            }
            Some(first) => {
                let mut child = me.to_vec();
                child.push(first.to_string());
                if !modules.contains(&child) {
                    continue; // another crate, or a name imported by another `use`
                }
                abs = me.to_vec();
            }
            None => continue,
        }
        abs.extend(segs.cloned());
        out.push(abs);
    }
    out
}

/// Modules of one layer may use one another, but not in a circle: `source::zip` building the
/// CALVIN reader's `Tree` and calling it while `source::calvin` reads zip's types and limits was
/// one (issue 34). Every file is a module; a path it names counts as its longest prefix that is
/// a module. A module naming one of its ancestors (a reader using `source::Split`, or
/// `source::ReadOptions`, which its parent defines and hands it) is the tree's own shape and not
/// counted; a parent using its children is.
#[test]
fn no_modules_use_each_other_in_a_circle() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rs_files(&src, &mut files);
    files.sort();
    files.retain(|f| f.file_name().is_some_and(|n| n != "main.rs"));
    let modules: Vec<Vec<String>> = files
        .iter()
        .map(|f| module_of(f.strip_prefix(&src).unwrap()))
        .collect();
    let mut edges: Vec<Vec<usize>> = vec![Vec::new(); modules.len()];
    let mut counted = 0;
    for (i, f) in files.iter().enumerate() {
        let me = &modules[i];
        let text = std::fs::read_to_string(f).unwrap();
        for p in named_paths(&text, me, &modules) {
            let Some(j) = (0..=p.len())
                .rev()
                .find_map(|n| modules.iter().position(|m| m[..] == p[..n]))
            else {
                continue;
            };
            let target = &modules[j];
            // Itself, or an ancestor (lib.rs's crate root included).
            if me.starts_with(target) {
                continue;
            }
            counted += 1;
            if !edges[i].contains(&j) {
                edges[i].push(j);
            }
        }
    }
    assert!(
        counted > 200,
        "counted only {counted} uses between modules: the scan is broken"
    );
    // Depth-first search; a module met again while on the path closes a circle.
    fn visit(
        i: usize,
        edges: &[Vec<usize>],
        state: &mut [u8],
        path: &mut Vec<usize>,
    ) -> Option<Vec<usize>> {
        state[i] = 1;
        path.push(i);
        for &j in &edges[i] {
            if state[j] == 1 {
                let from = path.iter().position(|&k| k == j).unwrap();
                let mut c = path[from..].to_vec();
                c.push(j);
                return Some(c);
            }
            if state[j] == 0 {
                if let Some(c) = visit(j, edges, state, path) {
                    return Some(c);
                }
            }
        }
        path.pop();
        state[i] = 2;
        None
    }
    let mut state = vec![0u8; modules.len()];
    for i in 0..modules.len() {
        if state[i] == 0 {
            if let Some(c) = visit(i, &edges, &mut state, &mut Vec::new()) {
                let names: Vec<String> = c.iter().map(|&k| modules[k].join("::")).collect();
                panic!("modules use each other in a circle: {}", names.join(" -> "));
            }
        }
    }
}

#[test]
fn the_circle_scan_sees_what_it_must() {
    let m = |s: &str| -> Vec<String> { s.split("::").map(String::from).collect() };
    let modules = [
        m("source"),
        m("source::calvin"),
        m("source::calvin::tree"),
        m("source::zip"),
    ];
    let text = "pub use tree::Tree;\nuse super::{zip::{self, Zip}, Dataset};\nlet t = crate::source::zip::open(); // crate::cli\nuse rayon::prelude::*;\n#[cfg(test)]\nuse crate::cli;";
    let paths: Vec<String> = named_paths(text, &m("source::calvin"), &modules)
        .iter()
        .map(|p| p.join("::"))
        .collect();
    assert_eq!(
        paths,
        [
            "source::calvin::tree::Tree",
            "source::zip",
            "source::zip::Zip",
            "source::Dataset",
            "source::zip::open"
        ]
    );
}
