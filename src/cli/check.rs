//! `dmdflow check` and `dmdflow graph --dot`: graphs validated, or drawn, without running.

use std::path::{Path, PathBuf};

use super::console::{parse_overrides, print_report};
use crate::exit;
use crate::graph;

/// `dmdflow check`: every file, every problem.
pub(super) fn check(
    files: &[PathBuf],
    set: &[String],
    bulk: bool,
    quiet: bool,
) -> anyhow::Result<u8> {
    let Some(overrides) = parse_overrides(set)? else {
        return Ok(exit::INVALID);
    };
    let mut code = exit::OK;
    for file in files {
        let loaded = if bulk {
            graph::load_for_bulk(file, &overrides, None)
        } else {
            graph::load(file, &overrides)
        };
        match loaded {
            Ok(g) => {
                if !quiet {
                    println!(
                        "{}: ok ({} nodes, {} edges, {})",
                        file.display(),
                        g.nodes.len(),
                        g.edges.len(),
                        g.mode.name()
                    );
                }
            }
            Err(report) => {
                print_report(&report);
                code = exit::INVALID;
            }
        }
    }
    Ok(code)
}

/// `dmdflow graph GRAPH --dot`.
pub(super) fn graph_dot(file: &Path, set: &[String]) -> anyhow::Result<u8> {
    let Some(overrides) = parse_overrides(set)? else {
        return Ok(exit::INVALID);
    };
    match graph::load(file, &overrides) {
        Ok(g) => {
            print!("{}", graph::dot::to_dot(&g));
            Ok(exit::OK)
        }
        Err(report) => {
            print_report(&report);
            Ok(exit::INVALID)
        }
    }
}
