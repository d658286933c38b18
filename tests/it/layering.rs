//! The module order in ARCHITECTURE.md is kept by the code: every `crate::` and `super::`
//! path in `src/` may only reach a module at or below its own in that order, and no operator
//! (a file or folder below `src/ops/`) imports another. A helper that two layers (or two
//! operators) need belongs below both; this test names the file, line and modules when one
//! is imported from above or from beside.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The module order as ARCHITECTURE.md writes it: the fenced block after the heading
/// `## Module order`, bottom first, names separated by `<`.
fn module_order(architecture: &str) -> Vec<String> {
    let section = architecture
        .split("## Module order")
        .nth(1)
        .expect("ARCHITECTURE.md has a `## Module order` section");
    let block = section
        .split("```")
        .nth(1)
        .expect("the `## Module order` section has a fenced block");
    block
        .lines()
        .skip(1) // the fence's info string
        .flat_map(|line| line.split('<'))
        .map(|name| name.trim().trim_matches('`').to_owned())
        .filter(|name| !name.is_empty())
        .collect()
}

/// The modules `src/lib.rs` declares.
fn declared_modules(lib: &str) -> Vec<String> {
    lib.lines()
        .filter_map(|line| line.trim().strip_prefix("pub mod "))
        .filter_map(|rest| rest.strip_suffix(';'))
        .map(str::to_owned)
        .collect()
}

/// The module path of a file under `src/`: `ops/mcap_sink.rs` is `[ops, mcap_sink]`,
/// `ops/mod.rs` is `[ops]`, `lib.rs` is `[]`.
fn module_path(relative: &Path) -> Vec<String> {
    let mut parts: Vec<String> = relative
        .iter()
        .map(|p| p.to_string_lossy().into_owned())
        .collect();
    if let Some(last) = parts.pop() {
        let stem = last.trim_end_matches(".rs");
        if stem != "mod" && stem != "lib" {
            parts.push(stem.to_owned());
        }
    }
    parts
}

/// One path into another module: where it is and which top-level module it reaches.
#[derive(Debug, PartialEq)]
struct Reach {
    line: usize,
    target: String,
}

/// Drops a `//` comment from a line (doc links are not imports).
fn code_of(line: &str) -> &str {
    // Strings holding `//` (URLs in schemas) lose their tail too, which only hides text.
    line.split("//").next().unwrap_or("")
}

/// Every top-level module reached by a `crate::` or `super::` path in `text`, the source of
/// the module at `module`. Inline modules (`mod tests {`) deepen `super::` by one while they
/// are open; rustfmt closes them with a `}` at their own indentation.
fn reaches(module: &[String], text: &str) -> Vec<Reach> {
    reaches_below(module, text, &[])
}

/// As [`reaches`], for the modules directly below `within` (`[ops]`: the operators).
fn reaches_below(module: &[String], text: &str, within: &[String]) -> Vec<Reach> {
    let mut found = Vec::new();
    let mut inline: Vec<(String, String)> = Vec::new(); // (indent, name)
    // A `use` statement over several lines is read whole, from its first line.
    let mut statement = String::new();
    let mut statement_line = 0;
    for (number, raw) in text.lines().enumerate() {
        let number = number + 1;
        let code = code_of(raw);
        let indent: String = code.chars().take_while(|c| c.is_whitespace()).collect();
        let trimmed = code.trim();
        if let Some((open_indent, _)) = inline.last()
            && trimmed == "}"
            && indent == *open_indent
        {
            inline.pop();
            continue;
        }
        let base: Vec<String> = module
            .iter()
            .cloned()
            .chain(inline.iter().map(|(_, name)| name.clone()))
            .collect();
        if let Some(name) = inline_module(trimmed) {
            inline.push((indent, name));
            continue;
        }
        if statement.is_empty() {
            statement_line = number;
        }
        statement.push_str(trimmed);
        statement.push(' ');
        let in_use = statement.trim_start().starts_with("use ")
            || statement.trim_start().starts_with("pub use ")
            || statement.trim_start().starts_with("pub(crate) use ");
        if in_use && !trimmed.ends_with(';') {
            continue;
        }
        for target in targets(&base, &statement, within) {
            found.push(Reach {
                line: statement_line,
                target,
            });
        }
        statement.clear();
    }
    found
}

/// `mod tests {` and the like: the name of an inline module opened on this line.
fn inline_module(trimmed: &str) -> Option<String> {
    let rest = trimmed
        .strip_prefix("pub mod ")
        .or_else(|| trimmed.strip_prefix("pub(crate) mod "))
        .or_else(|| trimmed.strip_prefix("mod "))?;
    let name = rest.strip_suffix('{')?.trim();
    Some(name.to_owned())
}

/// The modules directly below `within` (top-level modules for `[]`) that the paths in `code`
/// reach from the module `base`; paths that stay inside the one of them `base` is in, or
/// leave `within`, are not listed.
fn targets(base: &[String], code: &str, within: &[String]) -> Vec<String> {
    let mut out = Vec::new();
    let bytes = code.as_bytes();
    let mut at = 0;
    while at < code.len() {
        let rest = &code[at..];
        let (start, after) = match (rest.find("crate::"), rest.find("super::")) {
            (Some(c), Some(s)) if c < s => (c, "crate"),
            (Some(c), None) => (c, "crate"),
            (_, Some(s)) => (s, "super"),
            (None, None) => break,
        };
        let begin = at + start;
        // A word ending in `crate` or `super` (e.g. `my_crate::`) is not a path root.
        let preceded = begin > 0 && {
            let c = bytes[begin - 1] as char;
            c.is_alphanumeric() || c == '_'
        };
        let mut path = &code[begin..];
        at = begin + after.len() + 2;
        if preceded {
            continue;
        }
        let mut resolved: Vec<String> = base.to_vec();
        if after == "crate" {
            resolved.clear();
            path = &path["crate::".len()..];
        } else {
            while let Some(next) = path.strip_prefix("super::") {
                resolved.pop();
                path = next;
            }
        }
        // Climb down from the resolved prefix to `within`, by the path's own segments.
        if !within.starts_with(&resolved) {
            // Still inside the importing module, or somewhere else below `within`'s parent.
            continue;
        }
        let mut inside = true;
        for segment in &within[resolved.len()..] {
            match path
                .strip_prefix(segment.as_str())
                .and_then(|p| p.strip_prefix("::"))
            {
                Some(rest) => path = rest,
                None => inside = false,
            }
        }
        if !inside {
            continue;
        }
        if let Some(group) = path.strip_prefix('{') {
            out.extend(group_heads(group));
        } else {
            let head: String = path
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            if !head.is_empty() {
                out.push(head);
            }
        }
    }
    out
}

/// The first segment of every path in a `{a::b, c, d::{e, f}}` group (text after the `{`).
fn group_heads(group: &str) -> Vec<String> {
    let mut heads = Vec::new();
    let mut depth = 0;
    let mut current = String::new();
    let mut taking = true;
    for c in group.chars() {
        match c {
            '{' => {
                depth += 1;
                taking = false;
            }
            '}' if depth == 0 => break,
            '}' => depth -= 1,
            ',' if depth == 0 => {
                heads.push(std::mem::take(&mut current));
                taking = true;
            }
            ':' => taking = false,
            c if taking && (c.is_alphanumeric() || c == '_') => current.push(c),
            _ => {}
        }
    }
    heads.push(current);
    heads.retain(|h| !h.is_empty() && h != "self");
    heads
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    entries.sort();
    for path in entries {
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// Every import that runs upward, as `file:line: ...` lines.
fn upward_imports(src: &Path, order: &[String]) -> Vec<String> {
    let rank: HashMap<&str, usize> = order
        .iter()
        .enumerate()
        .map(|(i, m)| (m.as_str(), i))
        .collect();
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let mut problems = Vec::new();
    for file in files {
        let relative = file.strip_prefix(src).unwrap();
        if relative == Path::new("main.rs") {
            continue; // the binary: `crate::` there is not the library
        }
        let module = module_path(relative);
        let Some(own) = module.first() else {
            continue; // lib.rs declares the modules, it imports none
        };
        let text = std::fs::read_to_string(&file).unwrap();
        for reach in reaches(&module, &text) {
            if reach.target == *own {
                continue;
            }
            let (Some(&from), Some(&to)) =
                (rank.get(own.as_str()), rank.get(reach.target.as_str()))
            else {
                continue; // an item of lib.rs, not a module
            };
            if to > from {
                problems.push(format!(
                    "src/{}:{}: `{own}` imports `{}`, which is above it in ARCHITECTURE.md's module order",
                    relative.display(),
                    reach.line,
                    reach.target
                ));
            }
        }
    }
    problems
}

/// Every import of one operator's module by another's, as `file:line: ...` lines. An
/// operator is a file or folder below `src/ops/`; `registry` and `ops/mod.rs` list them and
/// are not operators. What two operators share belongs below `ops`.
fn operator_imports(src: &Path) -> Vec<String> {
    let mut files = Vec::new();
    rust_files(&src.join("ops"), &mut files);
    let ops = vec!["ops".to_owned()];
    let mut problems = Vec::new();
    for file in files {
        let relative = file.strip_prefix(src).unwrap();
        let module = module_path(relative);
        let Some(own) = module.get(1).filter(|m| *m != "registry") else {
            continue;
        };
        let text = std::fs::read_to_string(&file).unwrap();
        for reach in reaches_below(&module, &text, &ops) {
            if reach.target != *own && reach.target != "registry" {
                problems.push(format!(
                    "src/{}:{}: operator `{own}` imports operator `{}`: move what they share below `ops`",
                    relative.display(),
                    reach.line,
                    reach.target
                ));
            }
        }
    }
    problems
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn layering_imports_run_only_downward() {
    let architecture = std::fs::read_to_string(root().join("ARCHITECTURE.md")).unwrap();
    let order = module_order(&architecture);
    let problems = upward_imports(&root().join("src"), &order);
    assert!(
        problems.is_empty(),
        "imports that run upward:\n{}",
        problems.join("\n")
    );
}

#[test]
fn layering_operators_import_no_other_operator() {
    let problems = operator_imports(&root().join("src"));
    assert!(
        problems.is_empty(),
        "operators that import other operators:\n{}",
        problems.join("\n")
    );
}

#[test]
fn layering_checker_sees_one_operator_reaching_another() {
    let module = vec!["ops".to_owned(), "shard_write".to_owned()];
    let text = "\
use crate::ops::decode::encode;
use crate::ops::{registry, label::LabelRule};
use super::synthesize::Synthesize;
use crate::augment::label;
fn f() { crate::ops::shard_write::x(); }
";
    let ops = vec!["ops".to_owned()];
    let found: Vec<(usize, String)> = reaches_below(&module, text, &ops)
        .into_iter()
        .map(|r| (r.line, r.target))
        .collect();
    let expected: Vec<(usize, String)> = [
        (1, "decode"),
        (2, "registry"),
        (2, "label"),
        (3, "synthesize"),
        (5, "shard_write"),
    ]
    .into_iter()
    .map(|(l, t)| (l, t.to_owned()))
    .collect();
    assert_eq!(found, expected);
    // Inside an operator's own folder, `super::` is the operator itself.
    let nested = vec!["ops".to_owned(), "decode".to_owned(), "rectify".to_owned()];
    let found: Vec<String> = reaches_below(
        &nested,
        "use super::{DecodeConfig, MAX_SIDE};\nuse super::super::label::X;\n",
        &ops,
    )
    .into_iter()
    .map(|r| r.target)
    .collect();
    assert_eq!(found, ["label"]);
}

#[test]
fn layering_order_names_every_module_once() {
    let architecture = std::fs::read_to_string(root().join("ARCHITECTURE.md")).unwrap();
    let lib = std::fs::read_to_string(root().join("src/lib.rs")).unwrap();
    let mut order = module_order(&architecture);
    let mut declared = declared_modules(&lib);
    let listed = order.len();
    order.sort();
    order.dedup();
    assert_eq!(order.len(), listed, "a module is listed twice");
    declared.sort();
    assert_eq!(
        order, declared,
        "ARCHITECTURE.md's module order and src/lib.rs's modules differ"
    );
}

#[test]
fn layering_checker_sees_paths_of_every_form() {
    let module = vec!["augment".to_owned(), "sample".to_owned()];
    let text = "\
use std::path::Path;
use crate::frame::Frame;
use crate::{geometry, ops::perturb_sample::log_name};
use crate::{
    models::x,
    sim::{a, b},
};
// use crate::cli::exit; (a comment)
fn f() { crate::bulk::run(); my_crate::x(); }
use super::label;

#[cfg(test)]
mod tests {
    use super::*;
    use super::super::super::transport::Emitter;
}
use super::super::runtime;
";
    let found: Vec<(usize, String)> = reaches(&module, text)
        .into_iter()
        .map(|r| (r.line, r.target))
        .collect();
    let expected: Vec<(usize, String)> = [
        (2, "frame"),
        (3, "geometry"),
        (3, "ops"),
        (4, "models"),
        (4, "sim"),
        (9, "bulk"),
        (15, "transport"),
        (17, "runtime"),
    ]
    .into_iter()
    .map(|(l, t)| (l, t.to_owned()))
    .collect();
    assert_eq!(found, expected);
}

#[test]
fn layering_checker_reports_an_upward_import() {
    let dir = std::env::temp_dir().join(format!("dmdflow-layering-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("low")).unwrap();
    std::fs::write(dir.join("lib.rs"), "pub mod low;\npub mod high;\n").unwrap();
    std::fs::write(dir.join("low/mod.rs"), "//! low\nuse crate::high::Thing;\n").unwrap();
    std::fs::write(dir.join("high.rs"), "use crate::low;\n").unwrap();
    let order = vec!["low".to_owned(), "high".to_owned()];
    let problems = upward_imports(&dir, &order);
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(
        problems,
        vec![
            "src/low/mod.rs:2: `low` imports `high`, which is above it in ARCHITECTURE.md's module order"
                .to_owned()
        ]
    );
}
