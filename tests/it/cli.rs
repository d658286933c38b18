//! The `dmdflow` binary as a user runs it: exit codes, where output goes, metrics files.

use std::path::Path;
use std::process::{Command, Output};

fn dmdflow(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dmdflow"))
        .args(args)
        .output()
        .unwrap()
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

fn write(dir: &Path, name: &str, contents: &str) -> String {
    let path = dir.join(name);
    std::fs::write(&path, contents).unwrap();
    path.display().to_string()
}

#[test]
fn check_reports_every_problem_with_location_and_exits_2() {
    let dir = tempfile::tempdir().unwrap();
    let file = write(
        dir.path(),
        "bad.toml",
        "[nodes.src]\nop = \"test-patern\"\n[nodes.sink]\nop = \"discard\"\ndelay = 1\n",
    );
    let out = dmdflow(&["check", &file]);
    assert_eq!(out.status.code(), Some(2));
    let stderr = text(&out.stderr);
    assert!(
        stderr.contains(&format!("{file}:2:6: error[unknown-op]")),
        "{stderr}"
    );
    assert!(
        stderr.contains(&format!("{file}:5:1: error[unknown-param]")),
        "{stderr}"
    );
    assert!(
        stderr.contains(&format!("{file}:3:8: error[unconnected-input]")),
        "{stderr}"
    );
    assert!(stderr.contains("3 problems found"), "{stderr}");
    assert!(out.stdout.is_empty());
}

#[test]
fn check_accepts_the_shipped_graphs() {
    let graphs = Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs/fanout.toml");
    let out = dmdflow(&["check", graphs.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    assert!(text(&out.stdout).contains("ok (3 nodes, 2 edges, offline)"));
}

#[test]
fn run_writes_metrics_and_is_silent_when_quiet() {
    let dir = tempfile::tempdir().unwrap();
    let graph = write(
        dir.path(),
        "g.toml",
        "[nodes.src]\nop = \"test-pattern\"\ncount = 20\nwidth = 8\nheight = 8\n\
         [nodes.sink]\nop = \"discard\"\ninputs.frames = \"src.image\"\n",
    );
    let metrics = dir.path().join("m.json");
    let out = dmdflow(&[
        "run",
        &graph,
        "--quiet",
        "--metrics",
        metrics.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    assert!(out.stderr.is_empty() && out.stdout.is_empty());
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&metrics).unwrap()).unwrap();
    assert_eq!(m["outcome"], "complete");
    let nodes = m["nodes"].as_array().unwrap();
    let sink = nodes.iter().find(|n| n["node"] == "sink").unwrap();
    assert_eq!(sink["items_in"], 20);
    assert_eq!(sink["inputs"][0]["from"], "src.image");
    assert_eq!(sink["inputs"][0]["dropped"], 0);
    assert!(sink["busy_secs"].as_f64().unwrap() >= 0.0);
}

#[test]
fn a_failing_node_exits_1_naming_the_node() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("images")).unwrap();
    std::fs::write(dir.path().join("images/00000.jpg"), b"not a jpeg").unwrap();
    let graph = write(
        dir.path(),
        "g.toml",
        "[nodes.files]\nop = \"image-files\"\ndir = \"images\"\n\
         [nodes.dec]\nop = \"decode\"\ninputs.compressed = \"files.images\"\n\
         [nodes.log]\nop = \"frame-log\"\npath = \"out.jsonl\"\ninputs.frames = \"dec.image\"\n",
    );
    let out = dmdflow(&["run", &graph]);
    assert_eq!(out.status.code(), Some(1));
    let stderr = text(&out.stderr);
    assert!(
        stderr.contains("error: node `dec` (decode) failed"),
        "{stderr}"
    );
    assert!(stderr.contains("00000.jpg"), "{stderr}");
    assert!(!dir.path().join("out.jsonl").exists());

    // Skipped, the only image leaves nothing to write: exit 4 (not 3, data lost), with the
    // skip counted and the empty output named.
    let skip = dmdflow(&["run", &graph, "--set", "dec.on_error=skip"]);
    let said = text(&skip.stderr);
    assert_eq!(skip.status.code(), Some(4), "{said}");
    assert!(said.contains("1 x undecodable"), "{said}");
    assert!(said.contains("the run wrote nothing"), "{said}");
}

#[test]
fn a_path_that_check_can_see_is_missing_fails_check_not_run() {
    let dir = tempfile::tempdir().unwrap();
    let graph = write(
        dir.path(),
        "g.toml",
        "[nodes.files]\nop = \"image-files\"\ndir = \"nowhere\"\n\
         [nodes.sink]\nop = \"discard\"\ninputs.frames = \"files.images\"\n",
    );
    let out = dmdflow(&["run", &graph]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        text(&out.stderr)
            .contains("error[param-invalid]: node `files`: parameter `dir`: cannot list"),
        "{}",
        text(&out.stderr)
    );
}

#[test]
fn ops_lists_every_operator_from_the_registry() {
    let out = dmdflow(&["ops", "--json"]);
    assert_eq!(out.status.code(), Some(0));
    let ops: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let names: Vec<&str> = ops
        .as_array()
        .unwrap()
        .iter()
        .map(|o| o["name"].as_str().unwrap())
        .collect();
    let expected: Vec<&str> = dmdflow::ops::registry::all()
        .iter()
        .map(|s| s.name)
        .collect();
    assert_eq!(names, expected);
    let decode = ops
        .as_array()
        .unwrap()
        .iter()
        .find(|o| o["name"] == "decode")
        .unwrap();
    assert_eq!(
        decode["inputs"][0]["type"],
        serde_json::json!({"kind": "compressed-image"})
    );
    let on_error = decode["params"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == "on_error")
        .unwrap();
    assert_eq!(on_error["type"], "one of \"fail\", \"skip\"");
    assert_eq!(on_error["default"], "\"fail\"");

    let one = dmdflow(&["ops", "decod"]);
    assert_eq!(one.status.code(), Some(2));
    assert!(text(&one.stderr).contains("did you mean `decode`?"));
}

#[test]
fn graph_dot_draws_nodes_and_typed_edges() {
    let graphs = Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs/fanout.toml");
    let out = dmdflow(&["graph", graphs.to_str().unwrap(), "--dot"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    let dot = text(&out.stdout);
    assert!(dot.starts_with("digraph \"fanout\" {"), "{dot}");
    assert!(
        dot.contains("\"src\" -> \"slow\" [label=\"image -> frames\\nimage | block x4\"];"),
        "{dot}"
    );
}

#[test]
fn usage_errors_exit_2() {
    assert_eq!(dmdflow(&["run"]).status.code(), Some(2));
    assert_eq!(dmdflow(&["frobnicate"]).status.code(), Some(2));
    let out = dmdflow(&["run", "x.toml", "--set", "nonsense"]);
    assert_eq!(out.status.code(), Some(2));
}
