//! The engine's modules depend on each other one way: no module imports one that depends on
//! it, directly or through others. Read from the sources: every `crate::…`, `super::…` and
//! `self::…` path and every path through a child module, mapped to the module (file) it
//! names. Inline modules count as their file, `#[cfg(test)]` code is left out (a test may
//! look anywhere).
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

type Module = Vec<String>;

fn module_of(rel: &Path) -> Module {
    let mut parts: Vec<String> = rel.iter().map(|p| p.to_string_lossy().into_owned()).collect();
    let file = parts.pop().unwrap_or_default();
    match file.as_str() {
        "lib.rs" | "mod.rs" => {}
        f => parts.push(f.trim_end_matches(".rs").to_string()),
    }
    parts
}

fn collect(dir: &Path, root: &Path, out: &mut BTreeMap<Module, String>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir).expect("src/ is readable").flatten().collect();
    entries.sort_by_key(|e| e.path());
    for e in entries {
        let path = e.path();
        if path.is_dir() {
            collect(&path, root, out);
        } else if path.extension().is_some_and(|x| x == "rs") {
            let rel = path.strip_prefix(root).expect("under src/");
            let text = std::fs::read_to_string(&path).expect("a source file is readable");
            out.insert(module_of(rel), text);
        }
    }
}

/// The paths a source names, as absolute module paths (before mapping to a known module).
fn referenced_paths(module: &Module, text: &str, children: &BTreeSet<String>) -> Vec<Module> {
    let mut refs = Vec::new();
    // Depth of inline `mod x {` blocks: `super::` inside one names the file's own module.
    let mut depth = 0i64;
    let mut inline_starts: Vec<i64> = Vec::new();
    for line in text.lines() {
        let code = line.split("//").next().unwrap_or("");
        if code.trim_start().starts_with("#[cfg(test)]") {
            break; // tests sit at the end of a file
        }
        let trimmed = code.trim_start();
        let is_inline_mod = (trimmed.starts_with("mod ")
            || trimmed.starts_with("pub mod ")
            || trimmed.starts_with("pub(crate) mod "))
            && trimmed.trim_end().ends_with('{');
        if is_inline_mod {
            inline_starts.push(depth);
        }
        let inline = inline_starts.len();
        let bytes = code.as_bytes();
        let mut i = 0;
        while i < bytes.len() {
            let ident_start = i == 0
                || !(bytes[i - 1].is_ascii_alphanumeric() || bytes[i - 1] == b'_' || bytes[i - 1] == b':');
            if ident_start && (bytes[i].is_ascii_alphabetic() || bytes[i] == b'_') {
                let mut j = i;
                while j < bytes.len()
                    && (bytes[j].is_ascii_alphanumeric() || bytes[j] == b'_' || bytes[j] == b':')
                {
                    j += 1;
                }
                let path: Vec<&str> = code[i..j].split("::").filter(|s| !s.is_empty()).collect();
                if code[i..j].contains("::") {
                    let mut abs: Module = match path[0] {
                        "crate" => Vec::new(),
                        "self" => module.clone(),
                        "super" => {
                            let ups = path.iter().take_while(|p| **p == "super").count();
                            let ups = ups.saturating_sub(inline);
                            module[..module.len().saturating_sub(ups)].to_vec()
                        }
                        first if children.contains(first) => module.clone(),
                        _ => {
                            i = j;
                            continue;
                        }
                    };
                    let rest = path.iter().skip_while(|p| ["crate", "self", "super"].contains(p));
                    abs.extend(rest.map(|s| s.to_string()));
                    refs.push(abs);
                }
                i = j;
            } else {
                i += 1;
            }
        }
        depth += code.matches('{').count() as i64 - code.matches('}').count() as i64;
        while inline_starts.last().is_some_and(|&d| depth <= d) {
            inline_starts.pop();
        }
    }
    refs
}

/// The module graph of `src/`: each module and the modules it names.
fn module_graph(src: &Path) -> BTreeMap<Module, BTreeSet<Module>> {
    let mut files = BTreeMap::new();
    collect(src, src, &mut files);
    let known: BTreeSet<Module> = files.keys().cloned().collect();
    let mut graph = BTreeMap::new();
    for (module, text) in &files {
        let children: BTreeSet<String> = known
            .iter()
            .filter(|m| m.len() == module.len() + 1 && m.starts_with(module))
            .map(|m| m[module.len()].clone())
            .collect();
        let mut deps = BTreeSet::new();
        for path in referenced_paths(module, text, &children) {
            // The longest prefix that is a module file: `crate::gpu::pool::GpuBuffer` → gpu::pool.
            let target = (0..=path.len()).rev().map(|k| path[..k].to_vec()).find(|p| known.contains(p));
            if let Some(t) = target {
                // A module names its ancestors' items (`super::u32_of`) and the crate root's
                // re-exports; neither is a dependency on a sibling.
                if &t != module && !module.starts_with(&t) {
                    deps.insert(t);
                }
            }
        }
        graph.insert(module.clone(), deps);
    }
    graph
}

fn name(m: &Module) -> String {
    if m.is_empty() {
        "crate".into()
    } else {
        m.join("::")
    }
}

/// One cycle of the graph, if it has any.
fn find_cycle(graph: &BTreeMap<Module, BTreeSet<Module>>) -> Option<Vec<Module>> {
    fn visit(
        m: &Module,
        graph: &BTreeMap<Module, BTreeSet<Module>>,
        state: &mut BTreeMap<Module, u8>,
        stack: &mut Vec<Module>,
    ) -> Option<Vec<Module>> {
        state.insert(m.clone(), 1);
        stack.push(m.clone());
        for d in graph.get(m).into_iter().flatten() {
            match state.get(d).copied().unwrap_or(0) {
                1 => {
                    let at = stack.iter().position(|s| s == d).unwrap_or(0);
                    let mut cycle = stack[at..].to_vec();
                    cycle.push(d.clone());
                    return Some(cycle);
                }
                0 => {
                    if let Some(c) = visit(d, graph, state, stack) {
                        return Some(c);
                    }
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(m.clone(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for m in graph.keys() {
        if state.get(m).copied().unwrap_or(0) == 0 {
            if let Some(c) = visit(m, graph, &mut state, &mut Vec::new()) {
                return Some(c);
            }
        }
    }
    None
}

/// A module's dependencies, counting those of its submodules (`ops` is everything in `ops/`).
fn family_deps(graph: &BTreeMap<Module, BTreeSet<Module>>, top: &str) -> BTreeSet<String> {
    graph
        .iter()
        .filter(|(m, _)| m.first().is_some_and(|f| f == top))
        .flat_map(|(_, deps)| deps.iter().filter_map(|d| d.first().cloned()))
        .filter(|d| d != top)
        .collect()
}

/// Fails on an import circle between the files of `graph`, or between its top-level modules.
fn assert_no_circle(what: &str, graph: &BTreeMap<Module, BTreeSet<Module>>) {
    if let Some(cycle) = find_cycle(graph) {
        let names: Vec<String> = cycle.iter().map(name).collect();
        panic!("{what}: import circle: {}", names.join(" → "));
    }
    // The same between the crate's top-level modules (a folder counts as one).
    let tops: BTreeSet<String> = graph.keys().filter_map(|m| m.first().cloned()).collect();
    let top_graph: BTreeMap<Module, BTreeSet<Module>> = tops
        .iter()
        .map(|t| (vec![t.clone()], family_deps(graph, t).into_iter().map(|d| vec![d]).collect()))
        .collect();
    if let Some(cycle) = find_cycle(&top_graph) {
        let names: Vec<String> = cycle.iter().map(name).collect();
        panic!("{what}: import circle between top-level modules: {}", names.join(" → "));
    }
}

/// `a` depends on `b` in `graph` (the reader sees the edges everyone knows are there, or it
/// reads nothing).
fn assert_edge(graph: &BTreeMap<Module, BTreeSet<Module>>, a: &[&str], b: &str) {
    let a: Module = a.iter().map(|s| s.to_string()).collect();
    let deps = graph.get(&a).unwrap_or_else(|| panic!("{} is read", name(&a)));
    assert!(
        deps.iter().any(|d| d.first().is_some_and(|f| f == b)),
        "{} must be seen to depend on {b}: {deps:?}",
        name(&a)
    );
}

#[test]
fn no_module_imports_one_that_depends_on_it() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let graph = module_graph(&src);
    assert_edge(&graph, &["ops", "linear"], "gpu");
    assert_no_circle("src", &graph);
}

/// The same of the lab (`lab/src`: the library, and the command line's `main.rs` and `cli/`
/// beside it, which only the binary names).
#[test]
fn no_lab_module_imports_one_that_depends_on_it() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("lab/src");
    let graph = module_graph(&src);
    assert_edge(&graph, &["experiment", "trainer"], "experiment");
    assert_no_circle("lab/src", &graph);
}

#[test]
fn the_reader_finds_a_planted_circle() {
    let dir = std::env::temp_dir().join(format!("tgraph-module-graph-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("a")).expect("temp dir");
    std::fs::write(dir.join("lib.rs"), "pub mod a;\npub mod b;\npub mod d;\n").expect("write");
    std::fs::write(dir.join("a/mod.rs"), "pub mod c;\n").expect("write");
    std::fs::write(dir.join("a/c.rs"), "use crate::b::thing;\npub fn f() {}\n").expect("write");
    std::fs::write(dir.join("b.rs"), "pub fn g() { super::a::c::f() }\n").expect("write");
    // Test code may look anywhere: d's test naming b is no dependency of d.
    std::fs::write(dir.join("d.rs"), "pub fn h() {}\n#[cfg(test)]\nmod tests { use crate::b::g; }\n")
        .expect("write");
    let graph = module_graph(&dir);
    let cycle = find_cycle(&graph).expect("a::c → b → a::c is a circle");
    let names: Vec<String> = cycle.iter().map(name).collect();
    assert!(graph[&vec!["d".to_string()]].is_empty(), "{graph:?}");
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(names, ["a::c", "b", "a::c"]);
}
