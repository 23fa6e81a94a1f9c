//! The dependency rules each folder's README states, checked with `cargo tree`:
//!
//! - `drivers` (sans-IO codecs and the bus trait) pulls in no async runtime, no recording format,
//!   and neither the emulator nor the daemon;
//! - `sim-bus` (the emulator) pulls in no async runtime, no recording format and not the daemon;
//! - the daemon built without its default `sim` feature (the hardware path) does not contain the
//!   emulator;
//! - `tandemctl` (`ctl`) and the protocol crate (`proto`) are clients only: no async runtime, no
//!   recording format, no plotting, no linear algebra, not the daemon;
//! - and, reading the source rather than `cargo tree`: no cycles among tandem-daemon's top-level
//!   modules (see "No cycles among tandem-daemon's top-level modules" below).
//!
//! Only normal dependencies count (`-e normal`): tests may use anything. The tree is the host
//! platform's: `--target all` would need crates for other platforms (Windows console support and
//! the like) that an `--offline` run on Linux never downloaded.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ has a parent").to_path_buf()
}

/// The names of every crate in the normal-dependency tree of `package` (itself included).
fn dependency_names(package: &str, extra: &[&str]) -> BTreeSet<String> {
    let root = workspace_root();
    let manifest = root.join("Cargo.toml");
    let output = Command::new(env!("CARGO"))
        .current_dir(&root)
        .arg("tree")
        .arg("--manifest-path")
        .arg(&manifest)
        .args(["--offline", "-e", "normal", "--prefix", "none", "-p", package])
        .args(extra)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", env!("CARGO")));
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "cargo tree -p {package} {extra:?} failed ({}):\n{stderr}", output.status);
    // Each line is `name vX.Y.Z [(path)] [(*)]`; with --prefix none there is no indentation.
    let names: BTreeSet<String> =
        stdout.lines().filter_map(|l| l.split_whitespace().next()).map(str::to_string).collect();
    assert!(names.contains(package), "cargo tree -p {package} did not list {package} itself:\n{stdout}");
    names
}

fn assert_free_of(package: &str, extra: &[&str], forbidden: &[&str]) {
    let names = dependency_names(package, extra);
    let found: Vec<&str> = forbidden.iter().copied().filter(|f| names.contains(*f)).collect();
    assert!(
        found.is_empty(),
        "{package} {extra:?} must not depend on {found:?}; run `cargo tree -p {package} {} -e normal -i {}` to see why",
        extra.join(" "),
        found.first().copied().unwrap_or_default(),
    );
}

#[test]
fn drivers_have_no_runtime_no_recorder_no_emulator_no_daemon() {
    assert_free_of("tandem-drivers", &[], &["tokio", "mcap", "tandem-sim", "tandem-daemon"]);
}

#[test]
fn sim_has_no_runtime_no_recorder_no_daemon() {
    assert_free_of("tandem-sim", &[], &["tokio", "mcap", "tandem-daemon"]);
}

#[test]
fn daemon_hardware_path_has_no_emulator() {
    assert_free_of("tandem-daemon", &["--no-default-features"], &["tandem-sim"]);
}

/// What a client of the socket API must not pull in.
const NOT_IN_A_CLIENT: &[&str] = &["tokio", "mcap", "plotters", "nalgebra", "tandem-daemon"];

#[test]
fn tandemctl_is_a_client_only() {
    assert_free_of("tandem-ctl", &[], NOT_IN_A_CLIENT);
    assert!(dependency_names("tandem-ctl", &[]).contains("tandem-proto"), "tandemctl speaks through tandem-proto");
}

#[test]
fn the_protocol_crate_is_a_client_only() {
    assert_free_of("tandem-proto", &[], NOT_IN_A_CLIENT);
}

#[test]
fn the_check_sees_real_edges() {
    // Guards the parser: with its default features the daemon does list the emulator and tokio,
    // so an empty or misparsed tree cannot pass the rules above by accident.
    let names = dependency_names("tandem-daemon", &[]);
    for expected in ["tandem-sim", "tandem-drivers", "tandem-proto", "tokio", "mcap", "plotters", "nalgebra"] {
        assert!(names.contains(expected), "tandem-daemon should list {expected}: {names:?}");
    }
}

// ---------------------------------------------------------------------------------------------
// No cycles among tandem-daemon's top-level modules
// ---------------------------------------------------------------------------------------------
//
// A module's edges are the first path segment after `crate::` (or after a `super::` chain that
// climbs to the crate root) anywhere in daemon/src/<module>.rs and daemon/src/<module>/**.
// Comments (so doc links too), string and char literals, and items under `#[cfg(test)]` do not
// count. lib.rs is not a node: its `pub use crate::a::b [as c];` re-exports make `crate::b`
// (or `crate::c`) an edge to `a`, so a transitional path counts where the code now lives.

type Graph = std::collections::BTreeMap<String, BTreeSet<String>>;

/// `text` with comments and string/char literals blanked (newlines kept).
fn strip_comments_and_literals(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    let blank = |out: &mut Vec<u8>, s: &[u8]| out.extend(s.iter().map(|&c| if c == b'\n' { b'\n' } else { b' ' }));
    while i < b.len() {
        let rest = &b[i..];
        if rest.starts_with(b"//") {
            let end = rest.iter().position(|&c| c == b'\n').unwrap_or(rest.len());
            blank(&mut out, &rest[..end]);
            i += end;
        } else if rest.starts_with(b"/*") {
            let (mut depth, mut j) = (0usize, 0);
            while j < rest.len() {
                if rest[j..].starts_with(b"/*") {
                    depth += 1;
                    j += 2;
                } else if rest[j..].starts_with(b"*/") {
                    depth -= 1;
                    j += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    j += 1;
                }
            }
            blank(&mut out, &rest[..j]);
            i += j;
        } else if rest[0] == b'r'
            && (rest.get(1) == Some(&b'"') || rest.get(1) == Some(&b'#'))
            && (i == 0 || !(b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'_'))
        {
            let hashes = rest[1..].iter().take_while(|&&c| c == b'#').count();
            if rest.get(1 + hashes) != Some(&b'"') {
                out.push(rest[0]);
                i += 1;
                continue;
            }
            let close: Vec<u8> = std::iter::once(b'"').chain(std::iter::repeat_n(b'#', hashes)).collect();
            let body = 2 + hashes;
            let end = rest[body..]
                .windows(close.len())
                .position(|w| w == close)
                .map_or(rest.len(), |p| body + p + close.len());
            blank(&mut out, &rest[..end]);
            i += end;
        } else if rest[0] == b'"' {
            let mut j = 1;
            while j < rest.len() && rest[j] != b'"' {
                j += if rest[j] == b'\\' { 2 } else { 1 };
            }
            let end = (j + 1).min(rest.len());
            blank(&mut out, &rest[..end]);
            i += end;
        } else if rest[0] == b'\'' {
            // A char literal ('x', '\n', '\u{..}') or a lifetime ('a, no closing quote).
            let end = if rest.get(1) == Some(&b'\\') {
                rest[2..].iter().position(|&c| c == b'\'').map(|p| p + 3)
            } else {
                let ch = std::str::from_utf8(&rest[1..]).ok().and_then(|s| s.chars().next()).map_or(1, char::len_utf8);
                (rest.get(1 + ch) == Some(&b'\'')).then_some(2 + ch)
            };
            match end {
                Some(e) => {
                    blank(&mut out, &rest[..e]);
                    i += e;
                }
                None => {
                    out.push(b'\'');
                    i += 1;
                }
            }
        } else {
            out.push(rest[0]);
            i += 1;
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// `code` (already stripped) without the items that follow a `#[cfg(test)]` attribute.
fn drop_test_items(code: &str) -> String {
    let mut out = code.to_string();
    while let Some(at) = out.find("#[cfg(test)]") {
        let b = out.as_bytes();
        let mut j = at + "#[cfg(test)]".len();
        let (mut paren, mut end) = (0i32, b.len());
        while j < b.len() {
            match b[j] {
                b'(' | b'[' => paren += 1,
                b')' | b']' => paren -= 1,
                b';' if paren == 0 => {
                    end = j + 1;
                    break;
                }
                b'{' if paren == 0 => {
                    let mut depth = 0;
                    while j < b.len() {
                        match b[j] {
                            b'{' => depth += 1,
                            b'}' => {
                                depth -= 1;
                                if depth == 0 {
                                    break;
                                }
                            }
                            _ => {}
                        }
                        j += 1;
                    }
                    end = (j + 1).min(b.len());
                    break;
                }
                _ => {}
            }
            j += 1;
        }
        out.replace_range(at..end, &" ".repeat(end - at));
    }
    out
}

fn ident_at(s: &str) -> &str {
    let end = s.find(|c: char| !(c.is_alphanumeric() || c == '_')).unwrap_or(s.len());
    &s[..end]
}

/// The first segment after each `crate::` (each item of a `crate::{..}` group) and after each
/// `super::` chain that climbs from `depth` (the file's module depth below the crate root)
/// to the root.
fn crate_paths(code: &str, depth: usize) -> BTreeSet<String> {
    let mut found = BTreeSet::new();
    let b = code.as_bytes();
    let word_start = |i: usize| i == 0 || !(b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'_' || b[i - 1] == b'$');
    let mut i = 0;
    while i < code.len() {
        let rest = &code[i..];
        let after = if rest.starts_with("crate::") && word_start(i) {
            Some(&rest["crate::".len()..])
        } else if rest.starts_with("super::") && word_start(i) && !(i >= 2 && &code[i - 2..i] == "::") {
            let mut r = rest;
            let mut ups = 0;
            while let Some(x) = r.strip_prefix("super::") {
                ups += 1;
                r = x.trim_start();
            }
            (ups >= depth).then_some(r)
        } else {
            None
        };
        if let Some(after) = after {
            let after = after.trim_start();
            if let Some(group) = after.strip_prefix('{') {
                let (mut d, mut item_start) = (0i32, true);
                for (k, c) in group.char_indices() {
                    match c {
                        '{' => d += 1,
                        '}' if d == 0 => break,
                        '}' => d -= 1,
                        ',' if d == 0 => item_start = true,
                        c if item_start && !c.is_whitespace() => {
                            item_start = false;
                            found.insert(ident_at(&group[k..]).to_string());
                        }
                        _ => {}
                    }
                }
            } else {
                found.insert(ident_at(after).to_string());
            }
        }
        i += rest.chars().next().map_or(1, char::len_utf8);
    }
    found.remove("");
    found
}

/// Top-level modules named in lib.rs, and the names its `pub use` lines re-export as modules
/// (`pub use crate::a::b;` and `pub use crate::a::b as c;` map b, or c, to a).
fn lib_modules(lib: &str) -> (BTreeSet<String>, std::collections::BTreeMap<String, String>) {
    let code = strip_comments_and_literals(lib);
    let mut modules = BTreeSet::new();
    let mut aliases = std::collections::BTreeMap::new();
    for stmt in code.split(';') {
        // Attributes (`#[cfg(feature = "sim")]`) are not part of the item.
        let mut item = String::new();
        let mut depth = 0;
        for (k, c) in stmt.char_indices() {
            match c {
                '#' if depth == 0 && stmt[k + 1..].trim_start().starts_with('[') => depth = -1,
                '[' if depth == -1 => depth = 1,
                '[' if depth > 0 => depth += 1,
                ']' if depth > 0 => depth -= 1,
                _ if depth == 0 => item.push(c),
                _ => {}
            }
        }
        let words: Vec<&str> = item.split_whitespace().skip_while(|w| *w == "pub" || w.starts_with("pub(")).collect();
        match words.as_slice() {
            ["mod", name] => {
                modules.insert((*name).to_string());
            }
            ["use", ..] => {
                // `crate::a::b [as c]`, or `crate::a::{b, c as d}`: each name maps to `a`.
                let path: String = words[1..].join(" ");
                let path = path.trim_start_matches("crate::").trim_start_matches("self::");
                let (head, items) = match path.split_once('{') {
                    Some((head, group)) => (head, group.trim_end_matches('}').split(',').collect::<Vec<_>>()),
                    None => ("", vec![path]),
                };
                for item in items {
                    let full = format!("{head}{}", item.trim());
                    let (p, alias) = match full.split_once(" as ") {
                        Some((p, a)) => (p.trim().to_string(), Some(a.trim().to_string())),
                        None => (full.clone(), None),
                    };
                    let segs: Vec<&str> = p.split("::").map(str::trim).collect();
                    let name = alias.unwrap_or_else(|| segs.last().copied().unwrap_or_default().to_string());
                    if segs.len() >= 2 && !name.is_empty() {
                        aliases.insert(name, segs[0].to_string());
                    }
                }
            }
            _ => {}
        }
    }
    (modules, aliases)
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The module graph of daemon/src: each top-level module and the top-level modules it names.
fn module_graph(src: &Path) -> Graph {
    let lib = std::fs::read_to_string(src.join("lib.rs")).unwrap();
    let (modules, aliases) = lib_modules(&lib);
    let mut graph = Graph::new();
    for m in &modules {
        let mut files = vec![src.join(format!("{m}.rs"))];
        rust_files(&src.join(m), &mut files);
        let mut edges = BTreeSet::new();
        for f in files.iter().filter(|f| f.exists()) {
            let rel = f.strip_prefix(src).unwrap();
            let mut depth = rel.components().count();
            if rel.ends_with("mod.rs") {
                depth -= 1;
            }
            let code = drop_test_items(&strip_comments_and_literals(&std::fs::read_to_string(f).unwrap()));
            for seg in crate_paths(&code, depth) {
                let target = aliases.get(&seg).cloned().unwrap_or(seg);
                if modules.contains(&target) && &target != m {
                    edges.insert(target);
                }
            }
        }
        graph.insert(m.clone(), edges);
    }
    graph
}

/// Every elementary cycle, each once, starting from its smallest module: `a -> b -> a`.
fn cycles(graph: &Graph) -> Vec<String> {
    fn walk(graph: &Graph, start: &str, path: &mut Vec<String>, found: &mut Vec<String>) {
        let last = path.last().cloned().unwrap_or_default();
        for next in graph.get(&last).into_iter().flatten() {
            if next == start {
                found.push(format!("{} -> {start}", path.join(" -> ")));
            } else if next.as_str() > start && !path.contains(next) && found.len() < 1000 {
                path.push(next.clone());
                walk(graph, start, path, found);
                path.pop();
            }
        }
    }
    let mut found = Vec::new();
    for start in graph.keys() {
        walk(graph, start, &mut vec![start.clone()], &mut found);
    }
    found
}

#[test]
fn daemon_modules_have_no_cycles() {
    let graph = module_graph(&workspace_root().join("daemon/src"));
    // Guards the scanner: edges that certainly exist are seen.
    assert!(graph.get("cycle").is_some_and(|e| e.contains("control")), "cycle -> control not seen: {graph:?}");
    let found = cycles(&graph);
    assert!(found.is_empty(), "module cycles in daemon/src ({}):\n{}", found.len(), found.join("\n"));
}

#[test]
fn the_module_scanner_reads_paths_as_the_compiler_does() {
    let src = r##"
//! See [`crate::doc_only`] and crate::comment.
use crate::{alpha, beta::{X, Y}, gamma::Z as W};
use super::super::delta::D;
fn f<'a>(x: &'a str) -> char { let _ = "crate::in_string"; let _ = r#"crate::raw"#; '"' }
/* crate::block /* nested */ crate::still */
#[cfg(test)]
mod tests { use crate::test_only; }
#[cfg(test)]
fn helper() { crate::test_fn(); }
pub fn g() { crate::epsilon::run(); super::zeta::go(); }
"##;
    let code = drop_test_items(&strip_comments_and_literals(src));
    let at_depth_2: Vec<String> = crate_paths(&code, 2).into_iter().collect();
    assert_eq!(at_depth_2, ["alpha", "beta", "delta", "epsilon", "gamma"]);
    let at_depth_1: Vec<String> = crate_paths(&code, 1).into_iter().collect();
    assert_eq!(at_depth_1, ["alpha", "beta", "delta", "epsilon", "gamma", "zeta"]);
    let (modules, aliases) = lib_modules(
        "pub mod cycle;\n#[cfg(feature = \"sim\")]\npub mod embedded;\n\
         pub use crate::cycle::runner; // transitional\npub use crate::config::service as service_config;\n\
         pub use crate::rec::{recorder, replay as play};\n",
    );
    assert_eq!(modules.into_iter().collect::<Vec<_>>(), ["cycle", "embedded"]);
    assert_eq!(aliases.get("runner").map(String::as_str), Some("cycle"));
    assert_eq!(aliases.get("service_config").map(String::as_str), Some("config"));
    assert_eq!(aliases.get("recorder").map(String::as_str), Some("rec"));
    assert_eq!(aliases.get("play").map(String::as_str), Some("rec"));
    let g: Graph = [("a", vec!["b"]), ("b", vec!["c", "a"]), ("c", vec!["a"])]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.into_iter().map(str::to_string).collect()))
        .collect();
    assert_eq!(cycles(&g), ["a -> b -> a", "a -> b -> c -> a"]);
}
