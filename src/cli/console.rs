//! What the commands share at the terminal: `--set` overrides parsed or refused, a graph's
//! problems printed for a person or a log, and the Ctrl-C flag.

use std::io::IsTerminal;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::exit;
use crate::graph::{GraphReport, Override};

/// None (after printing why) when an override is malformed.
pub(super) fn parse_overrides(set: &[String]) -> anyhow::Result<Option<Vec<Override>>> {
    let mut overrides = Vec::new();
    for text in set {
        match Override::parse(text) {
            Ok(o) => overrides.push(o),
            Err(e) => {
                eprintln!("error: --set {e}");
                return Ok(None);
            }
        }
    }
    Ok(Some(overrides))
}

pub(super) fn print_report(report: &GraphReport) {
    let stderr = std::io::stderr();
    if stderr.is_terminal() {
        eprint!("{}", report.render_fancy(true));
    } else {
        eprint!("{}", report.render_plain());
        eprintln!("{}", report.summary());
    }
}

/// Installs the Ctrl-C handler: the first sets the flag, the second exits at once.
pub(super) fn interrupt_flag() -> Arc<AtomicBool> {
    let interrupt = Arc::new(AtomicBool::new(false));
    {
        let interrupt = interrupt.clone();
        // A second Ctrl-C means "now": leave without draining.
        let result = ctrlc::set_handler(move || {
            if interrupt.swap(true, Ordering::SeqCst) {
                eprintln!("\ninterrupted again: exiting without cleaning up");
                std::process::exit(i32::from(exit::INTERRUPTED));
            }
            eprintln!(
                "\ninterrupted: stopping sources, flushing what is in flight (Ctrl-C again to quit now)"
            );
        });
        if let Err(e) = result {
            eprintln!("warning: cannot install the Ctrl-C handler: {e}");
        }
    }
    interrupt
}
