//! The library's modules form layers: each may use only the modules below it (no cycles,
//! no reaching up). Read from the `crate::` paths of every non-test source file, with
//! comments and `#[cfg(test)]` items left out (the rest of each file is read to its end).

mod common;

use std::collections::BTreeSet;
use std::path::Path;

/// Lowest first: a module may use the modules listed before it.
const LAYERS: &[&str] = &[
    "error",
    "stop",
    "switches",
    "cpu",
    "device",
    "io",
    "geometry",
    "test_util",
    "loss",
    "data",
    "model",
    "infer",
    "export",
    "eval",
    "train",
    "diagnose",
    "report",
    "recipe",
    "demo",
    "experiment",
    "bench",
    "cli",
];

/// `text` without its comments and the items under `#[cfg(test)]` (a test module, a
/// test helper function, a test-only `use`), read to the end of the file: code after a
/// test module is scanned like the rest.
fn without_test_code(text: &str) -> String {
    let code: String = text.lines().map(|l| l.split("//").next().unwrap_or("")).collect::<Vec<_>>().join("\n");
    let mut out = String::with_capacity(code.len());
    let mut rest = code.as_str();
    while let Some(at) = rest.find("#[cfg(test)]") {
        out.push_str(&rest[..at]);
        rest = &rest[at + "#[cfg(test)]".len()..];
        // The item ends at its first `;` when that comes before any `{` (`mod tests;`,
        // `use ...;`), else at the brace that closes its first `{`.
        let semicolon = rest.find(';');
        let brace = rest.find('{');
        match (semicolon, brace) {
            (Some(s), b) if b.is_none_or(|b| s < b) => rest = &rest[s + 1..],
            (_, Some(b)) => {
                let mut depth = 0usize;
                let mut end = rest.len();
                for (i, c) in rest[b..].char_indices() {
                    match c {
                        '{' => depth += 1,
                        '}' => {
                            depth -= 1;
                            if depth == 0 {
                                end = b + i + 1;
                                break;
                            }
                        }
                        _ => {}
                    }
                }
                rest = &rest[end..];
            }
            _ => rest = "",
        }
    }
    out.push_str(rest);
    out
}

/// The top-level modules `text` names through `crate::`, outside comments and test code.
fn used_modules(text: &str) -> BTreeSet<String> {
    let code = without_test_code(text);
    let mut used = BTreeSet::new();
    let mut rest = code.as_str();
    while let Some(at) = rest.find("crate::") {
        rest = &rest[at + "crate::".len()..];
        if let Some(group) = rest.strip_prefix('{') {
            let end = group.find('}').unwrap_or(group.len());
            for item in group[..end].split(',') {
                let name: String = item.trim().chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect();
                if !name.is_empty() {
                    used.insert(name);
                }
            }
        } else {
            let name: String = rest.chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect();
            used.insert(name);
        }
    }
    used
}

#[test]
fn modules_use_only_the_layers_below_them() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let files = common::rust_files(&src, false);
    let mut violations = Vec::new();
    let mut seen = BTreeSet::new();
    for file in &files {
        let rel = file.strip_prefix(&src).unwrap();
        let top = rel.components().next().unwrap().as_os_str().to_string_lossy().trim_end_matches(".rs").to_string();
        if top == "lib" || top == "main" {
            continue;
        }
        let rank =
            LAYERS.iter().position(|l| *l == top).unwrap_or_else(|| panic!("{top} (from {}) is not in LAYERS: place it", rel.display()));
        seen.insert(top.clone());
        for used in used_modules(&std::fs::read_to_string(file).unwrap()) {
            if used == top || !LAYERS.contains(&used.as_str()) {
                continue;
            }
            let used_rank = LAYERS.iter().position(|l| *l == used).unwrap();
            if used_rank > rank {
                violations.push(format!("{} uses crate::{used}, a layer above {top}", rel.display()));
            }
        }
    }
    assert!(violations.is_empty(), "modules reaching up:\n{}", violations.join("\n"));
    assert!(seen.contains("eval") && seen.contains("infer") && seen.len() > 10, "the scan found the modules: {seen:?}");
}

#[test]
fn the_scan_sees_grouped_and_inline_paths_and_skips_comments_and_tests() {
    let text = "use crate::{io, geometry::Intrinsics};\nfn f() { crate::train::x(); }\n// crate::cli in a comment\n#[cfg(test)]\nmod tests { use crate::demo; fn g() { if x { crate::bench::y() } } }";
    let used: Vec<String> = used_modules(text).into_iter().collect();
    assert_eq!(used, ["geometry", "io", "train"]);
}

#[test]
fn the_scan_reads_past_test_items_to_the_end_of_the_file() {
    let text = "#[cfg(test)]\nmod tests;\n#[cfg(test)]\nuse crate::demo::X;\n#[cfg(test)]\npub(crate) fn helper() -> u8 { crate::bench::z() }\nfn late() { crate::report::w(); }\n#[cfg(test)]\nmod more { fn h() { crate::cli::v() } }\nfn later() { crate::eval::u(); }";
    let used: Vec<String> = used_modules(text).into_iter().collect();
    assert_eq!(used, ["eval", "report"]);
}

/// Every `unsafe` block and `unsafe impl` under `src/cpu/` (the one module allowed them)
/// says why it is sound: a `SAFETY:` comment (or a `# Safety` contract) within the 8
/// lines above it.
#[test]
fn every_unsafe_block_states_its_safety_argument() {
    let files = common::rust_files(&Path::new(env!("CARGO_MANIFEST_DIR")).join("src/cpu"), false);
    let mut missing = Vec::new();
    for file in &files {
        let text = std::fs::read_to_string(file).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        for (i, line) in lines.iter().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            if code.contains("unsafe {") || code.contains("unsafe impl") {
                let context = lines[i.saturating_sub(8)..=i].join("\n");
                if !context.contains("SAFETY") && !context.contains("# Safety") {
                    missing.push(format!("{}:{}", file.display(), i + 1));
                }
            }
        }
    }
    assert!(files.len() > 5, "the scan found the kernels");
    assert!(missing.is_empty(), "unsafe without a SAFETY comment:\n{}", missing.join("\n"));
}
