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
