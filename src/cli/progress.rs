//! Progress while a graph runs: a bar on a terminal, a plain line every few seconds
//! otherwise, nothing with `--quiet`.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::runtime::{Progress, ProgressCallback};

pub enum Display {
    Quiet,
    Bar(ProgressBar),
    Lines,
}

/// How often plain progress lines are written.
const LINE_INTERVAL: Duration = Duration::from_secs(5);

impl Display {
    pub fn new(quiet: bool) -> Display {
        if quiet {
            Display::Quiet
        } else if std::io::stderr().is_terminal() {
            let bar = ProgressBar::with_draw_target(None, ProgressDrawTarget::stderr());
            bar.set_style(
                ProgressStyle::with_template(
                    "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} frames {msg}",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            Display::Bar(bar)
        } else {
            Display::Lines
        }
    }

    pub fn callback(&self) -> Option<ProgressCallback> {
        match self {
            Display::Quiet => None,
            Display::Bar(bar) => {
                let bar = bar.clone();
                Some(Box::new(move |p: &Progress| {
                    if let Some(total) = p.expected {
                        bar.set_length(total);
                    }
                    bar.set_position(p.produced);
                    bar.set_message(format!("{:.0}/s, {} at sinks", rate(p), p.consumed));
                }))
            }
            Display::Lines => {
                let mut last = Instant::now();
                Some(Box::new(move |p: &Progress| {
                    if last.elapsed() >= LINE_INTERVAL {
                        last = Instant::now();
                        let of = p.expected.map(|e| format!("/{e}")).unwrap_or_default();
                        eprintln!(
                            "progress: {}{of} frames read, {} at sinks, {:.0} frames/s, {:.0} s",
                            p.produced,
                            p.consumed,
                            rate(p),
                            p.elapsed.as_secs_f64()
                        );
                    }
                }))
            }
        }
    }

    pub fn finish(&self) {
        if let Display::Bar(bar) = self {
            bar.finish_and_clear();
        }
    }
}

fn rate(p: &Progress) -> f64 {
    let secs = p.elapsed.as_secs_f64();
    if secs > 0.0 {
        p.produced as f64 / secs
    } else {
        0.0
    }
}

/// The callback showing a bulk run's overall progress: one line rewritten in place on a
/// terminal, a plain line every few seconds otherwise, nothing with `--quiet`.
pub fn bulk_callback(quiet: bool) -> Option<crate::bulk::BulkProgressCallback> {
    if quiet {
        return None;
    }
    let terminal = std::io::stderr().is_terminal();
    let last = std::sync::Mutex::new(None::<Instant>);
    Some(Box::new(move |p: &crate::bulk::BulkProgress| {
        let line = bulk_line(p);
        if terminal {
            eprint!("\r\x1b[2K{line}");
            return;
        }
        let mut last = last.lock().unwrap_or_else(|e| e.into_inner());
        if last.is_none_or(|t| t.elapsed() >= LINE_INTERVAL) {
            *last = Some(Instant::now());
            eprintln!("progress: {line}");
        }
    }))
}

/// Ends the in-place line of a bulk run on a terminal.
pub fn bulk_finish(quiet: bool) {
    if !quiet && std::io::stderr().is_terminal() {
        eprintln!();
    }
}

fn bulk_line(p: &crate::bulk::BulkProgress) -> String {
    let secs = p.elapsed.as_secs_f64();
    let rate = if secs > 0.0 {
        p.frames as f64 / secs
    } else {
        0.0
    };
    let left = p.secs_left().map_or_else(
        || "time left unknown".to_owned(),
        |s| format!("~{s:.0} s left"),
    );
    let failed = if p.failed > 0 {
        format!(", {} failed", p.failed)
    } else {
        String::new()
    };
    format!(
        "{}/{} inputs ({} running{failed}), {} frames, {} samples, {rate:.0} frames/s, {secs:.0} s, {left}",
        p.inputs_finished, p.inputs_total, p.inputs_running, p.frames, p.samples
    )
}
