//! `dmdflow inspect` and `dmdflow preview`: what a log holds, and a contact sheet of what an
//! augmentation wrote, for a person to look at.

use std::path::Path;

use crate::exit;

/// `dmdflow inspect LOG`.
pub(super) fn inspect(file: &Path, json: bool) -> anyhow::Result<u8> {
    let report = crate::mcapio::inspect(file)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let text = report.to_string();
        print!("{text}");
        if !text.ends_with('\n') {
            println!();
        }
    }
    Ok(exit::OK)
}

/// `dmdflow preview DIR --out PNG`.
pub(super) fn preview(
    dir: &Path,
    options: &crate::augment::preview::PreviewOptions,
    quiet: bool,
) -> anyhow::Result<u8> {
    let summary = crate::augment::preview::contact_sheet(dir, options)?;
    if !quiet {
        println!(
            "wrote {}: {} rows of {} frames, {}x{} px",
            summary.out.display(),
            summary.rows.len(),
            summary.frames,
            summary.width,
            summary.height
        );
    }
    Ok(exit::OK)
}
