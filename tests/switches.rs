//! Every `INDOOR_GEONET_*` variable the code names is in the one registry
//! (`switches`), the documentation's table lists each, and `bench --list-switches`
//! prints them.

mod common;

use std::collections::BTreeSet;
use std::path::Path;

use indoor_geonet::switches::Switch;

fn names_in(text: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let mut rest = text;
    while let Some(at) = rest.find("INDOOR_GEONET_") {
        let name: String = rest[at..].chars().take_while(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || *c == '_').collect();
        let name = name.trim_end_matches('_');
        if name.len() > "INDOOR_GEONET".len() {
            out.insert(name.to_string()); // not the family name `INDOOR_GEONET_*` of prose
        }
        rest = &rest[at + 1..];
    }
    out
}

#[test]
fn the_registry_holds_every_switch_the_code_and_docs_name() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let registry: BTreeSet<String> = Switch::ALL.iter().map(|s| s.name().to_string()).collect();
    let code: String = common::rust_files(&root.join("src"), true).iter().map(|f| std::fs::read_to_string(f).unwrap()).collect();
    let named = names_in(&code);
    let unknown: Vec<&String> = named.difference(&registry).collect();
    assert!(unknown.is_empty(), "switches named in src/ but missing from switches: {unknown:?}");
    let docs = std::fs::read_to_string(root.join("docs/performance.md")).unwrap();
    let undocumented: Vec<&String> = registry.iter().filter(|n| !docs.contains(&format!("| `{n}` |"))).collect();
    assert!(undocumented.is_empty(), "switches without a row in docs/performance.md: {undocumented:?}");
    let out = common::bin().args(["bench", "--list-switches"]).output().unwrap();
    assert!(out.status.success());
    let listed = String::from_utf8_lossy(&out.stdout);
    assert!(registry.iter().all(|n| listed.contains(n.as_str())), "{listed}");
}
