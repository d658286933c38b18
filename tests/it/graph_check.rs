//! Graph validation: every shipped graph checks clean, and each kind of broken graph gets
//! its exact diagnostic, with line and column.

use crate::support;

use std::path::Path;

use dmdflow::graph::{self, Override, validate};

/// (what is wrong, graph text, code, line, column, message)
const BROKEN: &[(&str, &str, &str, usize, usize, &str)] = &[
    (
        "unknown operator",
        "[nodes.src]\nop = \"test-patern\"\n",
        "unknown-op",
        2,
        6,
        "node `src`: unknown operator `test-patern`",
    ),
    (
        "unknown input port",
        "[nodes.src]\nop = \"test-pattern\"\n[nodes.sink]\nop = \"discard\"\ninputs.frame = \"src.image\"\n",
        "unknown-port",
        5,
        8,
        "node `sink`: operator `discard` has no input port `frame`",
    ),
    (
        "unknown output port",
        "[nodes.src]\nop = \"test-pattern\"\n[nodes.sink]\nop = \"discard\"\ninputs.frames = \"src.images\"\n",
        "unknown-port",
        5,
        17,
        "input `sink.frames`: node `src` (test-pattern) has no output port `images`",
    ),
    (
        "port type mismatch",
        "[nodes.src]\nop = \"test-pattern\"\n[nodes.dec]\nop = \"decode\"\ninputs.compressed = \"src.image\"\n[nodes.sink]\nop = \"discard\"\ninputs.frames = \"dec.image\"\n",
        "type-mismatch",
        5,
        21,
        "input `dec.compressed` expects compressed-image, but `src.image` produces image",
    ),
    (
        "cycle",
        "[nodes.a]\nop = \"decode\"\ninputs.raw = \"b.image\"\n[nodes.b]\nop = \"decode\"\ninputs.raw = \"a.image\"\n",
        "cycle",
        6,
        14,
        "the graph has a cycle: b -> a -> b",
    ),
    (
        "unconnected required input",
        "[nodes.src]\nop = \"test-pattern\"\n[nodes.sink]\nop = \"discard\"\n",
        "unconnected-input",
        3,
        8,
        "node `sink`: required input `frames` (any) is not connected",
    ),
    (
        "duplicate node",
        "[nodes.src]\nop = \"test-pattern\"\n[nodes.sink]\nop = \"discard\"\ninputs.frames = \"src.image\"\n[nodes.src]\nop = \"test-pattern\"\n",
        "duplicate-node",
        6,
        8,
        "node `src` is declared twice",
    ),
    (
        "unknown parameter",
        "[nodes.src]\nop = \"test-pattern\"\ncuont = 3\n[nodes.sink]\nop = \"discard\"\ninputs.frames = \"src.image\"\n",
        "unknown-param",
        3,
        1,
        "node `src`: operator `test-pattern` has no parameter `cuont`",
    ),
    (
        "ill-typed parameter",
        "[nodes.src]\nop = \"test-pattern\"\ncount = \"ten\"\n[nodes.sink]\nop = \"discard\"\ninputs.frames = \"src.image\"\n",
        "param-type",
        3,
        9,
        "node `src`: parameter `count`: expected integer, found string \"ten\"",
    ),
    (
        "negative count for an unsigned parameter",
        "[nodes.src]\nop = \"test-pattern\"\ncount = -1\n[nodes.sink]\nop = \"discard\"\ninputs.frames = \"src.image\"\n",
        "param-type",
        3,
        9,
        "node `src`: parameter `count`: expected an integer of at least 0, found -1",
    ),
    (
        "enum parameter with a near miss",
        "[nodes.src]\nop = \"test-pattern\"\n[nodes.dec]\nop = \"decode\"\non_error = \"skp\"\ninputs.raw = \"src.image\"\n",
        "param-type",
        5,
        12,
        "node `dec`: parameter `on_error`: expected one of \"fail\", \"skip\", found \"skp\" (did you mean \"skip\"?)",
    ),
    (
        "parameter out of the operator's range",
        "[nodes.src]\nop = \"test-pattern\"\nwidth = 0\n[nodes.sink]\nop = \"discard\"\ninputs.frames = \"src.image\"\n",
        "param-invalid",
        3,
        9,
        "node `src`: parameter `width`: width and height must be 1 to 8192",
    ),
    (
        "missing required parameter",
        "[nodes.src]\nop = \"test-pattern\"\n[nodes.log]\nop = \"frame-log\"\ninputs.frames = \"src.image\"\n",
        "missing-param",
        3,
        8,
        "node `log`: operator `frame-log` needs parameter `path`",
    ),
    (
        "unknown upstream node",
        "[nodes.src]\nop = \"test-pattern\"\n[nodes.sink]\nop = \"discard\"\ninputs.frames = \"scr.image\"\n",
        "unknown-node",
        5,
        17,
        "input `sink.frames` names node `scr`, which the graph does not declare",
    ),
    (
        "bad reference",
        "[nodes.src]\nop = \"test-pattern\"\n[nodes.sink]\nop = \"discard\"\ninputs.frames = \"src\"\n",
        "bad-reference",
        5,
        17,
        "input `sink.frames`: `src` is not of the form \"node.port\"",
    ),
    (
        "unknown edge policy",
        "[nodes.src]\nop = \"test-pattern\"\n[nodes.sink]\nop = \"discard\"\ninputs.frames = { from = \"src.image\", policy = \"drop-newest\" }\n",
        "edge-setting",
        5,
        48,
        "input `sink.frames`: policy must be \"block\" or \"drop-oldest\", found \"drop-newest\"",
    ),
    (
        "unknown graph mode",
        "[graph]\nmode = \"onlin\"\n[nodes.src]\nop = \"test-pattern\"\n[nodes.sink]\nop = \"discard\"\ninputs.frames = \"src.image\"\n",
        "setting-type",
        2,
        8,
        "graph setting `mode`: expected \"offline\" or \"online\", found \"onlin\"",
    ),
    (
        "missing op",
        "[nodes.src]\ncount = 3\n",
        "missing-op",
        1,
        8,
        "node `src` has no `op`",
    ),
    (
        "TOML syntax error",
        "[nodes.src]\nop = \"test-pattern\n",
        "toml-syntax",
        2,
        19,
        "invalid TOML: invalid basic string, expected `\"`",
    ),
    (
        "empty graph",
        "# nothing\n",
        "empty-graph",
        1,
        1,
        "the graph has no nodes",
    ),
];

#[test]
fn each_broken_graph_gets_its_exact_diagnostic() {
    let mut failures = Vec::new();
    for (what, text, code, line, col, message) in BROKEN {
        let report = match validate("broken.toml", text, Path::new("broken.toml"), &[]) {
            Ok(_) => {
                failures.push(format!("{what}: passed validation"));
                continue;
            }
            Err(report) => report,
        };
        let found = report.problems.iter().find(|p| p.code == *code);
        let Some(problem) = found else {
            failures.push(format!(
                "{what}: no `{code}` problem in:\n{}",
                report.render_plain()
            ));
            continue;
        };
        let at = problem.span.as_ref().map(|s| report.line_col(s.start));
        if at != Some((*line, *col)) || problem.message != *message {
            failures.push(format!(
                "{what}: expected {line}:{col} `{message}`, found {at:?} `{}`",
                problem.message
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn all_problems_are_reported_at_once() {
    let text = "[nodes.src]\nop = \"test-pattern\"\ncuont = 3\n[nodes.dec]\nop = \"decod\"\n[nodes.sink]\nop = \"discard\"\ninputs.frames = \"src.imag\"\n";
    let report = validate("many.toml", text, Path::new("many.toml"), &[]).unwrap_err();
    let codes: Vec<&str> = report.problems.iter().map(|p| p.code).collect();
    assert_eq!(
        codes,
        ["unknown-param", "unknown-op", "unknown-port"],
        "{}",
        report.render_plain()
    );
}

#[test]
fn near_misses_get_a_hint() {
    let text = "[nodes.src]\nop = \"test-patern\"\n";
    let report = validate("hint.toml", text, Path::new("hint.toml"), &[]).unwrap_err();
    assert_eq!(
        report.problems[0].help.as_deref(),
        Some("did you mean `test-pattern`? (`dmdflow ops` lists the operators)")
    );
}

#[test]
fn the_terminal_rendering_shows_file_line_caret_and_hint() {
    let text = "[nodes.src]\nop = \"test-patern\"\n";
    let report = validate("graphs/x.toml", text, Path::new("graphs/x.toml"), &[]).unwrap_err();
    let rendered = report.render_fancy(false);
    let expected = "\
unknown-op

  × node `src`: unknown operator `test-patern`
   ╭─[graphs/x.toml:2:6]
 1 │ [nodes.src]
 2 │ op = \"test-patern\"
   ·      ──────┬──────
   ·            ╰── no operator of this name
   ╰────
  help: did you mean `test-pattern`? (`dmdflow ops` lists the operators)
";
    assert!(rendered.starts_with(expected), "rendered:\n{rendered}");
}

#[test]
fn overrides_reach_parameters_and_settings() {
    let text = "[nodes.src]\nop = \"test-pattern\"\n[nodes.sink]\nop = \"discard\"\ninputs.frames = \"src.image\"\n";
    let overrides = [
        Override::parse("src.count=7").unwrap(),
        Override::parse("graph.mode=online").unwrap(),
    ];
    let g = validate("o.toml", text, Path::new("o.toml"), &overrides).unwrap();
    assert_eq!(g.mode, graph::Mode::Online);
    assert_eq!(
        g.nodes[0].params.get("count"),
        Some(&toml::Value::Integer(7))
    );
    let bad = [Override::parse("src.count=many").unwrap()];
    let report = validate("o.toml", text, Path::new("o.toml"), &bad).unwrap_err();
    assert_eq!(
        report.problems[0].message,
        "node `src`: parameter `count`: expected integer, found string \"many\""
    );
    assert_eq!(
        report.problems[0].span, None,
        "command-line values have no place in the file"
    );
    let unknown = [Override::parse("scr.count=1").unwrap()];
    let report = validate("o.toml", text, Path::new("o.toml"), &unknown).unwrap_err();
    assert_eq!(report.problems.len(), 1, "{}", report.render_plain());
    assert_eq!(
        report.problems[0].help.as_deref(),
        Some("did you mean `src`?")
    );
}

#[test]
fn every_shipped_graph_checks_clean() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs");
    let mut checked = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            // Graphs that run the policy name the model the README's learning loop trains
            // (out/loop/dmd-warp); here it comes from the test models.
            let needs_policy = std::fs::read_to_string(&path)
                .unwrap()
                .contains("op = \"policy-infer\"");
            let text = std::fs::read_to_string(&path).unwrap();
            let mut overrides: Vec<graph::Override> = Vec::new();
            if needs_policy {
                let model = support::models_dir().join("policy_resnet18.onnx");
                overrides.push(
                    graph::Override::parse(&format!("policy.model={}", model.display())).unwrap(),
                );
            }
            // The diffusion graph names a user's exported models; here the contract-v2 test
            // models stand in (tests/it/models_reference.rs runs it on the exported reference).
            if text.contains("synthesizer = \"diffuse\"") {
                let models = support::models_dir();
                for (param, file) in [
                    ("encoder", "latent_encoder.onnx"),
                    ("score", "exact_score_cond.onnx"),
                    ("decoder", "latent_decoder.onnx"),
                ] {
                    let value = format!("synth.{param}={}", models.join(file).display());
                    overrides.push(graph::Override::parse(&value).unwrap());
                }
            }
            let camera = text.contains("op = \"gst-source\"");
            match graph::load(&path, &overrides) {
                Ok(_) if camera && !cfg!(feature = "gstreamer") => panic!(
                    "{} uses gst-source and checked clean in a build without the gstreamer feature",
                    path.display()
                ),
                Ok(_) => {}
                Err(report) if camera && !cfg!(feature = "gstreamer") => {
                    let text = report.render_plain();
                    assert!(
                        text.contains("the `gstreamer` cargo feature")
                            && text.contains("libgstreamer1.0-dev")
                            && text.contains("--features gstreamer"),
                        "{}: without the feature the check says what to build: {text}",
                        path.display()
                    );
                }
                Err(report) => panic!("{}", report.render_plain()),
            }
            checked += 1;
        }
    }
    assert!(checked > 0, "no graphs found in {}", dir.display());
}

#[test]
fn the_graph_format_document_example_checks_clean() {
    let doc = Path::new(env!("CARGO_MANIFEST_DIR")).join("schemas/graph-format.md");
    let text = std::fs::read_to_string(&doc).unwrap();
    let start = text.find("```toml\n").expect("a toml example") + "```toml\n".len();
    let end = start + text[start..].find("```").unwrap();
    if let Err(report) = validate("graph-format.md", &text[start..end], &doc, &[]) {
        panic!("{}", report.render_plain());
    }
}

/// Without the `gstreamer` feature a camera graph fails `dmdflow check` with exit 2, the
/// node's file:line, the feature and the Debian packages; `dmdflow ops` still lists the
/// operator and says it is not built in.
#[cfg(not(feature = "gstreamer"))]
#[test]
fn a_camera_graph_without_the_gstreamer_feature_fails_check_with_what_to_build() {
    let graph = Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs/record-franka.toml");
    let out = support::dmdflow()
        .arg("check")
        .arg(&graph)
        .output()
        .unwrap();
    let text = support::output_text(&out);
    assert_eq!(out.status.code(), Some(2), "{text}");
    // The node as a whole is at fault: the diagnostic points at its table's header.
    let camera_line = 1 + std::fs::read_to_string(&graph)
        .unwrap()
        .lines()
        .position(|l| l.trim() == "[nodes.camera]")
        .expect("record-franka.toml has a camera node");
    assert!(
        text.contains("the `gstreamer` cargo feature")
            && text.contains("apt-get install libgstreamer1.0-dev")
            && text.contains(&format!("record-franka.toml:{camera_line}")),
        "{text}"
    );
    let ops = support::dmdflow()
        .args(["ops", "gst-source"])
        .output()
        .unwrap();
    let listed = support::output_text(&ops);
    assert_eq!(ops.status.code(), Some(0), "{listed}");
    assert!(
        listed.contains("needs the `gstreamer` cargo feature (not in this build"),
        "{listed}"
    );
}
