//! The sheet: which frames become rows, the thumbnails decoded (pass 2), framed and
//! labelled, and the PNG written through `output`.

use super::*;
use crate::raster;

impl Layout {
    /// Chooses rows evenly across `candidates` and places their cells.
    pub(super) fn of(
        candidates: &[(&(String, u64), &Group)],
        index: &SampleIndex,
        options: &PreviewOptions,
    ) -> Result<Layout, PreviewError> {
        let rows_keys: Vec<_> = spread(candidates.len(), options.max_rows)
            .into_iter()
            .map(|i| {
                // Invariant: `spread` returns indices below `candidates.len()`.
                let (id, group) = candidates[i];
                let mut synthesized: Vec<&(u64, String)> = group.synthesized.iter().collect();
                synthesized.sort();
                let views = synthesized
                    .into_iter()
                    .take(options.max_views_per_row)
                    .map(|(_, k)| k)
                    .collect::<Vec<&String>>();
                (id, group.real.as_ref(), views)
            })
            .collect();
        let columns = 1 + rows_keys.iter().map(|r| r.2.len()).max().unwrap_or(0);
        let stride = u64::from(options.thumb + 2 * FRAME_WIDTH + GAP);
        let width = u64::from(GAP) + columns as u64 * stride;
        let height = u64::from(GAP) + rows_keys.len() as u64 * stride;
        if width > u64::from(MAX_SHEET_SIDE) || height > u64::from(MAX_SHEET_SIDE) {
            return Err(PreviewError::SheetTooLarge {
                width,
                height,
                limit: MAX_SHEET_SIDE,
            });
        }
        // All fit in u32: checked against MAX_SHEET_SIDE above.
        let stride = stride as u32;
        let rows = rows_keys
            .iter()
            .enumerate()
            .map(|(r, (id, real, views))| {
                let y = GAP + r as u32 * stride + FRAME_WIDTH;
                let cell = |key: &String, column: usize| {
                    // Invariant: every grouped key came from `metas`.
                    let meta = &index.metas[key];
                    PreviewCell {
                        key: key.clone(),
                        kind: meta.kind,
                        sample_index: meta.sample_index,
                        x: GAP + column as u32 * stride + FRAME_WIDTH,
                        y,
                        translation: meta.translation,
                        // Known once the thumbnails are decoded.
                        image_missing: true,
                    }
                };
                let mut cells: Vec<PreviewCell> = real.iter().map(|k| cell(k, 0)).collect();
                cells.extend(views.iter().enumerate().map(|(c, k)| cell(k, c + 1)));
                PreviewRow {
                    log: id.0.clone(),
                    frame: id.1,
                    cells,
                }
            })
            .collect();
        Ok(Layout {
            rows,
            width: width as u32,
            height: height as u32,
            stride,
        })
    }
}

/// Pass 2: decodes only the images that are shown, each fitted to a thumbnail.
pub(super) fn decode_thumbnails(
    shards: &[PathBuf],
    index: &SampleIndex,
    rows: &[PreviewRow],
    thumb: u32,
) -> Result<HashMap<String, RgbImage>, PreviewError> {
    let wanted: HashSet<&str> = rows
        .iter()
        .flat_map(|r| &r.cells)
        .map(|c| c.key.as_str())
        .collect();
    let wanted_shards: HashSet<usize> = wanted
        .iter()
        .filter_map(|k| index.image_entries.get(*k).map(|(s, _)| *s))
        .collect();
    let mut thumbs: HashMap<String, RgbImage> = HashMap::new();
    for (shard_index, shard) in shards.iter().enumerate() {
        if !wanted_shards.contains(&shard_index) {
            continue;
        }
        for_each_entry(shard, |key, extension, entry| {
            let is_chosen = index
                .image_entries
                .get(key)
                .is_some_and(|(s, e)| *s == shard_index && e == extension);
            if !is_chosen || !wanted.contains(key) {
                return Ok(());
            }
            let data = read_entry(entry, shard, key, extension, MAX_IMAGE_BYTES)?;
            let format = if extension.ends_with("png") {
                ImageFormat::Png
            } else {
                ImageFormat::Jpeg
            };
            let decoded = image::load_from_memory_with_format(&data, format).map_err(|source| {
                PreviewError::Image {
                    shard: shard.clone(),
                    entry: format!("{key}.{extension}"),
                    source,
                }
            })?;
            thumbs.insert(key.to_owned(), fit(&decoded.to_rgb8(), thumb));
            Ok(())
        })?;
    }
    Ok(thumbs)
}

/// The translation magnitude drawn at full length: the largest on the sheet.
pub(super) fn label_scale(rows: &[PreviewRow]) -> f64 {
    rows.iter()
        .flat_map(|r| &r.cells)
        .filter_map(|c| c.translation)
        .map(|[x, y, z]| x.hypot(y).max(z.abs()))
        .fold(0.0_f64, f64::max)
}

/// A thumbnail-sized grey square crossed by one diagonal, or by both when `crossed`.
pub(super) fn placeholder(thumb: u32, crossed: bool) -> RgbImage {
    let mut image = RgbImage::from_pixel(thumb, thumb, Rgb(THUMB_BACKGROUND));
    let t = thumb as f32 - 1.0;
    raster::line(&mut image, (0.0, 0.0), (t, t), EMPTY_COLOUR, 1.5);
    if crossed {
        raster::line(&mut image, (0.0, t), (t, 0.0), EMPTY_COLOUR, 1.5);
    }
    image
}

/// Draws every framed, labelled thumbnail onto the sheet.
pub(super) fn draw_sheet(
    layout: &Layout,
    thumbs: &HashMap<String, RgbImage>,
    label_scale: f64,
    thumb: u32,
) -> RgbImage {
    let mut sheet = RgbImage::from_pixel(layout.width, layout.height, Rgb(BACKGROUND));
    for (r, row) in layout.rows.iter().enumerate() {
        let y = GAP + r as u32 * layout.stride + FRAME_WIDTH;
        if row.cells.first().is_none_or(|c| c.kind != SampleKind::Real) {
            let empty = placeholder(thumb, true);
            place(&mut sheet, &empty, GAP + FRAME_WIDTH, y, EMPTY_COLOUR);
        }
        for cell in &row.cells {
            let mut image = match thumbs.get(&cell.key) {
                Some(t) => t.clone(),
                None => placeholder(thumb, false),
            };
            if let Some(translation) = cell.translation {
                draw_label(&mut image, translation, label_scale);
            }
            let colour = match cell.kind {
                SampleKind::Real => REAL_COLOUR,
                SampleKind::Synthesized => SYNTHESIZED_COLOUR,
            };
            place(&mut sheet, &image, cell.x, cell.y, colour);
        }
    }
    sheet
}

/// Encodes the sheet as PNG and writes it through the output commit cycle.
pub(super) fn save_png(sheet: &RgbImage, out: &Path) -> Result<(), PreviewError> {
    let png = crate::codecs::image_data::encode_rgb_png(sheet).map_err(|source| {
        PreviewError::Encode {
            path: out.to_path_buf(),
            source,
        }
    })?;
    crate::output::write_atomic(out, &png)?;
    Ok(())
}

/// Picks `rows` of `n` indices spread evenly, each the centre of its share; all when `n <= rows`.
pub(super) fn spread(n: usize, rows: usize) -> Vec<usize> {
    if n <= rows {
        return (0..n).collect();
    }
    (0..rows).map(|i| (2 * i + 1) * n / (2 * rows)).collect()
}

/// Scales `image` to fit a `side`×`side` square, keeping its aspect ratio, centred on a
/// neutral background.
pub(super) fn fit(image: &RgbImage, side: u32) -> RgbImage {
    let mut out = RgbImage::from_pixel(side, side, Rgb(THUMB_BACKGROUND));
    let (w, h) = image.dimensions();
    if w == 0 || h == 0 {
        return out;
    }
    let scale = f64::from(side) / f64::from(w.max(h));
    let tw = ((f64::from(w) * scale).round() as u32).clamp(1, side);
    let th = ((f64::from(h) * scale).round() as u32).clamp(1, side);
    let resized = image::imageops::resize(image, tw, th, image::imageops::FilterType::Triangle);
    image::imageops::replace(
        &mut out,
        &resized,
        i64::from((side - tw) / 2),
        i64::from((side - th) / 2),
    );
    out
}

/// Copies `thumb` onto `sheet` at (x, y) and draws a `FRAME_WIDTH` frame around it.
pub(super) fn place(sheet: &mut RgbImage, thumb: &RgbImage, x: u32, y: u32, colour: [u8; 3]) {
    let (w, h) = thumb.dimensions();
    let x0 = x.saturating_sub(FRAME_WIDTH);
    let y0 = y.saturating_sub(FRAME_WIDTH);
    for py in y0..(y + h + FRAME_WIDTH).min(sheet.height()) {
        for px in x0..(x + w + FRAME_WIDTH).min(sheet.width()) {
            sheet.put_pixel(px, py, Rgb(colour));
        }
    }
    image::imageops::replace(sheet, thumb, i64::from(x), i64::from(y));
}

/// Draws a label on a square thumbnail; `scale` is the magnitude drawn at full length.
pub(super) fn draw_label(thumb: &mut RgbImage, [x, y, z]: [f64; 3], scale: f64) {
    let side = thumb.width().min(thumb.height()) as f32;
    let centre = (
        (thumb.width() as f32 - 1.0) / 2.0,
        (thumb.height() as f32 - 1.0) / 2.0,
    );
    let thickness = (side / 64.0).max(2.0);
    let norm_xy = x.hypot(y);
    if (norm_xy == 0.0 && z == 0.0) || scale <= 0.0 {
        raster::disc(thumb, centre, thickness + 1.0, OUTLINE_COLOUR);
        raster::disc(thumb, centre, thickness, ARROW_COLOUR);
        return;
    }
    let radius = Z_CIRCLE_FRACTION * side * (z.abs() / scale) as f32;
    if radius >= 1.0 {
        if z > 0.0 {
            raster::disc(thumb, centre, radius + 1.0, OUTLINE_COLOUR);
            raster::disc(thumb, centre, radius, ARROW_COLOUR);
        } else {
            raster::ring(thumb, centre, radius, thickness + 2.0, OUTLINE_COLOUR);
            raster::ring(thumb, centre, radius, thickness, ARROW_COLOUR);
        }
    }
    if norm_xy > 0.0 {
        let length = ARROW_FRACTION * side * (norm_xy / scale) as f32;
        let tip = (
            centre.0 + (x / norm_xy) as f32 * length,
            centre.1 + (y / norm_xy) as f32 * length,
        );
        raster::arrow(thumb, centre, tip, OUTLINE_COLOUR, thickness + 2.0);
        raster::arrow(thumb, centre, tip, ARROW_COLOUR, thickness);
    }
}
