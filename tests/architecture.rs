//! The house rules of `src/` that a compiler does not check (ARCHITECTURE.md, "Invariants"):
//! no module imports a module that imports it back, however long the circle.
//!
//! A module's imports are the `crate::a::b` paths in its code (its `#[cfg(test)] mod tests` and
//! its comments left out), `super::x` paths, and the child modules it names as `child::`. Each
//! path counts as the longest module it names (`crate::agent::cacla::CaclaConfig` is
//! `agent::cacla`). A module's use of its own parents (`super::Primitive` in `render::gpu`) is
//! not an import: the parent contains it, and holds what its children share.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Module name (`agent::cacla`; `lib` and `main` for the roots) → its code.
fn modules() -> BTreeMap<String, String> {
    fn walk(dir: &Path, out: &mut BTreeMap<String, String>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(&p, out);
            } else if p.extension().is_some_and(|x| x == "rs") {
                let rel = p.strip_prefix("src").unwrap().with_extension("");
                let mut name = rel.to_string_lossy().replace('/', "::");
                if let Some(parent) = name.strip_suffix("::mod") {
                    name = parent.to_string();
                }
                out.insert(name, std::fs::read_to_string(&p).unwrap());
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(Path::new("src"), &mut out);
    out
}

/// The code of a module without its tests module (to its matching brace) and its comments.
fn code(text: &str) -> String {
    let marker = "#[cfg(test)]\nmod tests {";
    let text = match text.find(marker) {
        Some(i) => {
            let body = i + marker.len();
            let mut depth = 1;
            let end = text[body..]
                .char_indices()
                .find_map(|(k, c)| {
                    depth += (c == '{') as i32 - (c == '}') as i32;
                    (depth == 0).then_some(body + k + 1)
                })
                .unwrap_or(text.len());
            format!("{}{}", &text[..i], &text[end..])
        }
        None => text.to_string(),
    };
    text.lines()
        .map(|l| match l.find("//") {
            Some(i) => &l[..i],
            None => l,
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// The identifier path that starts at byte `i` of `s` (`a::b::C`), split.
fn path_at(s: &str, i: usize) -> Vec<&str> {
    let end = s[i..]
        .find(|c: char| !(c.is_alphanumeric() || c == '_' || c == ':'))
        .map_or(s.len(), |k| i + k);
    s[i..end].split("::").filter(|p| !p.is_empty()).collect()
}

/// Module → the modules it imports.
fn imports(mods: &BTreeMap<String, String>) -> BTreeMap<String, BTreeSet<String>> {
    let mut edges: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for (m, text) in mods {
        let c = code(text);
        let mut add = |parts: Vec<&str>| {
            // The longest prefix that is a module.
            for k in (1..=parts.len()).rev() {
                let t = parts[..k].join("::");
                if mods.contains_key(&t) {
                    if &t != m && !m.starts_with(&format!("{t}::")) {
                        edges.entry(m.clone()).or_default().insert(t);
                    }
                    return;
                }
            }
        };
        for (i, _) in c.match_indices("crate::") {
            add(path_at(&c, i + "crate::".len()));
        }
        let parent: Vec<&str> = m.split("::").collect();
        let parent = &parent[..parent.len() - 1];
        for (i, _) in c.match_indices("super::") {
            let mut parts = parent.to_vec();
            parts.extend(path_at(&c, i + "super::".len()));
            add(parts);
        }
        // Children named by a relative path (`gpu::GpuRenderer` inside `render`).
        for child in mods.keys() {
            let Some(short) = child.strip_prefix(&format!("{m}::")) else {
                continue;
            };
            if short.contains("::") {
                continue;
            }
            let pat = format!("{short}::");
            let named = c.match_indices(&pat).any(|(i, _)| {
                let before = c[..i].chars().next_back();
                !before.is_some_and(|b| b.is_alphanumeric() || b == '_' || b == ':')
                    || c[..i].ends_with("self::")
            });
            if named {
                edges.entry(m.clone()).or_default().insert(child.clone());
            }
        }
    }
    edges
}

/// Every circle of `edges` (each found once, from its smallest module).
fn circles(edges: &BTreeMap<String, BTreeSet<String>>) -> Vec<Vec<String>> {
    fn walk(
        start: &str,
        at: &str,
        path: &mut Vec<String>,
        edges: &BTreeMap<String, BTreeSet<String>>,
        out: &mut Vec<Vec<String>>,
    ) {
        for next in edges.get(at).into_iter().flatten() {
            if next == start {
                out.push(path.clone());
            } else if next.as_str() > start && !path.contains(next) {
                path.push(next.clone());
                walk(start, next, path, edges, out);
                path.pop();
            }
        }
    }
    let mut out = Vec::new();
    for m in edges.keys() {
        walk(m, m, &mut vec![m.clone()], edges, &mut out);
    }
    out
}

#[test]
fn no_module_imports_a_module_that_imports_it_back() {
    let mods = modules();
    assert!(mods.contains_key("train") && mods.contains_key("agent::cacla"));
    let found = circles(&imports(&mods));
    let shown: Vec<String> = found
        .iter()
        .map(|c| format!("{} -> {}", c.join(" -> "), c[0]))
        .collect();
    assert!(shown.is_empty(), "import circles:\n{}", shown.join("\n"));
}

/// The checker itself: it finds a circle of three, one of siblings through `super::`, one
/// through a child's path, one through code after a tests module, and ignores comments, tests
/// and a child's use of its parent.
#[test]
fn the_checker_finds_circles_and_only_circles() {
    let mods: BTreeMap<String, String> = [
        ("a", "use crate::b::X;\n// crate::c::Y is only a comment\n"),
        ("b", "fn f() { crate::c::g(); }\n"),
        (
            "c",
            "use crate::a;\n#[cfg(test)]\nmod tests {\n use crate::d::Z;\n}\n",
        ),
        ("d", "use crate::c::g;\n#[cfg(test)]\nmod tests {\n fn t() { let _ = format!(\"{}\", 1); }\n}\nuse crate::z::W;\n"),
        ("z", "use crate::d::Q;\n"),
        ("e", "use sub::Thing;\n"),
        ("e::sub", "use super::Other;\n"),
        ("f", "pub mod x;\npub mod y;\n"),
        ("f::x", "use super::y::Q;\n"),
        ("f::y", "use super::x::R;\n"),
        ("g", "use crate::h::S;\nuse inner::T;\n"),
        ("g::inner", "use crate::h::U;\n"),
        ("h", "use crate::g::inner::V;\n"),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect();
    let found = circles(&imports(&mods));
    assert_eq!(
        found,
        vec![
            vec!["a".to_string(), "b".into(), "c".into()],
            vec!["d".to_string(), "z".into()],
            vec!["f::x".to_string(), "f::y".into()],
            vec!["g::inner".to_string(), "h".into()],
        ]
    );
}
