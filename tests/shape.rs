//! The codebase's shape: the top-level modules of `src/` form no import cycle (dependencies
//! point down: data types, then the pipeline, then the entry points), and the README stays a
//! user's manual.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const README_MAX_LINES: usize = 150;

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

/// The text of a file without its unit tests (which may reach anywhere) and comments.
fn code_of(text: &str) -> String {
    let text = match text.find("#[cfg(test)]\nmod tests") {
        Some(at) => &text[..at],
        None => text,
    };
    text.lines().map(|l| l.split("//").next().unwrap_or("")).collect::<Vec<_>>().join("\n")
}

/// The modules a file names: `crate::m` anywhere, and each `m` of `use crate::{m, ...}`.
fn named_modules(code: &str) -> BTreeSet<String> {
    let ident = |s: &str| s.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect::<String>();
    let mut out = BTreeSet::new();
    for (at, _) in code.match_indices("crate::") {
        let rest = &code[at + "crate::".len()..];
        match rest.strip_prefix('{') {
            Some(group) => {
                let group = &group[..group.find('}').unwrap_or(group.len())];
                out.extend(group.split(',').map(|part| ident(part.trim())));
            }
            None => {
                out.insert(ident(rest));
            }
        }
    }
    out
}

/// Module -> the modules it uses, for the library's top-level modules (`src/m.rs`, `src/m/`).
fn module_graph(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let top = |p: &Path| {
        let rel = p.strip_prefix(src).unwrap();
        let first = rel.components().next().unwrap().as_os_str().to_string_lossy().to_string();
        first.trim_end_matches(".rs").to_string()
    };
    let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for f in &files {
        let m = top(f);
        if m == "bin" || m == "lib" {
            continue;
        }
        graph.entry(m).or_default();
    }
    for f in &files {
        let m = top(f);
        if !graph.contains_key(&m) {
            continue;
        }
        let used = named_modules(&code_of(&std::fs::read_to_string(f).unwrap()));
        let known: Vec<String> = used.into_iter().filter(|u| *u != m && graph.contains_key(u)).collect();
        graph.get_mut(&m).unwrap().extend(known);
    }
    graph
}

/// The cycles of the graph, as their members (Tarjan's strongly connected components).
fn cycles(graph: &BTreeMap<String, BTreeSet<String>>) -> Vec<Vec<String>> {
    struct Walk<'a> {
        graph: &'a BTreeMap<String, BTreeSet<String>>,
        index: BTreeMap<&'a str, usize>,
        low: BTreeMap<&'a str, usize>,
        stack: Vec<&'a str>,
        found: Vec<Vec<String>>,
    }
    impl<'a> Walk<'a> {
        fn visit(&mut self, v: &'a str) {
            let n = self.index.len();
            self.index.insert(v, n);
            self.low.insert(v, n);
            self.stack.push(v);
            for w in &self.graph[v] {
                if !self.index.contains_key(w.as_str()) {
                    self.visit(w);
                    self.low.insert(v, self.low[v].min(self.low[w.as_str()]));
                } else if self.stack.contains(&w.as_str()) {
                    self.low.insert(v, self.low[v].min(self.index[w.as_str()]));
                }
            }
            if self.low[v] == self.index[v] {
                let at = self.stack.iter().rposition(|x| *x == v).unwrap();
                let members: Vec<String> = self.stack.drain(at..).map(String::from).collect();
                if members.len() > 1 {
                    self.found.push(members);
                }
            }
        }
    }
    let mut walk = Walk { graph, index: BTreeMap::new(), low: BTreeMap::new(), stack: Vec::new(), found: Vec::new() };
    for v in graph.keys() {
        if !walk.index.contains_key(v.as_str()) {
            walk.visit(v);
        }
    }
    walk.found
}

#[test]
fn the_top_level_modules_form_no_cycle() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let graph = module_graph(&src);
    assert!(
        graph.contains_key("pipeline") && graph["pipeline"].contains("config"),
        "the graph was not read: {graph:?}"
    );
    let found = cycles(&graph);
    let explain = |c: &Vec<String>| {
        c.iter()
            .map(|m| format!("{m} -> {:?}", graph[m].iter().filter(|u| c.contains(u)).collect::<Vec<_>>()))
            .collect::<Vec<_>>()
            .join("; ")
    };
    assert!(
        found.is_empty(),
        "import cycles among src/ modules: {}",
        found.iter().map(explain).collect::<Vec<_>>().join(" | ")
    );
}

#[test]
fn the_cycle_check_finds_a_cycle() {
    let graph: BTreeMap<String, BTreeSet<String>> =
        [("a", vec!["b"]), ("b", vec!["c"]), ("c", vec!["a"]), ("d", vec!["a"])]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v.into_iter().map(String::from).collect()))
            .collect();
    assert_eq!(cycles(&graph), vec![vec!["a".to_string(), "b".to_string(), "c".to_string()]]);
    assert_eq!(
        named_modules("use crate::{error::Error, model};\nlet x = crate::views::schedule();"),
        ["error", "model", "views"].into_iter().map(String::from).collect()
    );
    assert!(named_modules(&code_of("// see crate::views\nfn f() {}")).is_empty());
}

#[test]
fn the_readme_is_a_short_manual() {
    let readme = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md")).unwrap();
    let lines = readme.lines().count();
    assert!(
        lines <= README_MAX_LINES,
        "README.md has {lines} lines; keep it at most {README_MAX_LINES} (details go in docs/)"
    );
}
