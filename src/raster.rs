//! Drawing on RGB8 images, for every picture dmdflow writes (the preview's contact sheets,
//! the trainer's loss curves, the experiment's chart): clipped pixels and rectangles, crisp
//! one-pixel lines, anti-aliased strokes, discs, rings and arrows, and one 5x7 bitmap font.
//! Everything clips at the image's edges and draws nothing for non-finite input, so a caller
//! never has to bound its coordinates first.

use image::{Rgb, RgbImage};

/// Sets one pixel; outside the image, nothing.
pub fn put(img: &mut RgbImage, x: i64, y: i64, colour: [u8; 3]) {
    if x >= 0 && y >= 0 && x < i64::from(img.width()) && y < i64::from(img.height()) {
        img.put_pixel(x as u32, y as u32, Rgb(colour));
    }
}

/// Fills the rectangle [x0, x1) x [y0, y1), clipped to the image.
pub fn fill_rect(img: &mut RgbImage, (x0, y0): (i64, i64), (x1, y1): (i64, i64), colour: [u8; 3]) {
    let (w, h) = (i64::from(img.width()), i64::from(img.height()));
    for y in y0.max(0)..y1.min(h) {
        for x in x0.max(0)..x1.min(w) {
            img.put_pixel(x as u32, y as u32, Rgb(colour));
        }
    }
}

/// A one-pixel line from `a` to `b`, every pixel exactly `colour` (no blending): for
/// charts, whose curves are counted and compared by colour.
pub fn thin_line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), colour: [u8; 3]) {
    if ![a.0, a.1, b.0, b.1].iter().all(|v| v.is_finite()) {
        return;
    }
    let steps = (b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil();
    // Bounded so a huge coordinate cannot make the loop run for ever; the image clips.
    let n = (steps.min(1e5) as i64).max(1);
    for i in 0..=n {
        let t = i as f64 / n as f64;
        put(
            img,
            (a.0 + (b.0 - a.0) * t).round() as i64,
            (a.1 + (b.1 - a.1) * t).round() as i64,
            colour,
        );
    }
}

/// Anti-aliased shape rasteriser: `distance(px, py)` is how far a pixel centre lies outside
/// the shape (negative inside); only the given bounding box is visited. Pixels within the
/// shape's core get exactly `colour`, its edge is blended.
fn paint(
    rgb: &mut RgbImage,
    bounds: (f32, f32, f32, f32),
    colour: [u8; 3],
    distance: impl Fn(f32, f32) -> f32,
) {
    let (min_x, min_y, max_x, max_y) = bounds;
    if rgb.width() == 0 || rgb.height() == 0 {
        return;
    }
    // Clamp in float space first so huge coordinates cannot overflow the casts or loops.
    let x0 = min_x.floor().max(0.0);
    let y0 = min_y.floor().max(0.0);
    let x1 = max_x.ceil().min(rgb.width() as f32 - 1.0);
    let y1 = max_y.ceil().min(rgb.height() as f32 - 1.0);
    if !(x0 <= x1 && y0 <= y1) {
        return;
    }
    for py in y0 as u32..=y1 as u32 {
        for px in x0 as u32..=x1 as u32 {
            let coverage = (0.5 - distance(px as f32, py as f32)).clamp(0.0, 1.0);
            if coverage > 0.0 {
                let pixel = rgb.get_pixel_mut(px, py);
                for (channel, &target) in pixel.0.iter_mut().zip(&colour) {
                    let blended =
                        f32::from(*channel) * (1.0 - coverage) + f32::from(target) * coverage;
                    *channel = blended.round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
}

/// An anti-aliased stroke of `thickness` pixels from `a` to `b` (pixel-centre coordinates).
pub fn line(rgb: &mut RgbImage, a: (f32, f32), b: (f32, f32), colour: [u8; 3], thickness: f32) {
    let half = thickness / 2.0;
    let margin = half + 1.0;
    let bounds = (
        a.0.min(b.0) - margin,
        a.1.min(b.1) - margin,
        a.0.max(b.0) + margin,
        a.1.max(b.1) + margin,
    );
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let length_sq = dx * dx + dy * dy;
    paint(rgb, bounds, colour, |px, py| {
        let t = if length_sq > 0.0 {
            (((px - a.0) * dx + (py - a.1) * dy) / length_sq).clamp(0.0, 1.0)
        } else {
            0.0
        };
        (px - (a.0 + t * dx)).hypot(py - (a.1 + t * dy)) - half
    });
}

/// A filled, anti-aliased disc.
pub fn disc(rgb: &mut RgbImage, centre: (f32, f32), radius: f32, colour: [u8; 3]) {
    let m = radius + 1.0;
    let bounds = (centre.0 - m, centre.1 - m, centre.0 + m, centre.1 + m);
    paint(rgb, bounds, colour, |px, py| {
        (px - centre.0).hypot(py - centre.1) - radius
    });
}

/// An anti-aliased circle of `thickness` pixels.
pub fn ring(rgb: &mut RgbImage, centre: (f32, f32), radius: f32, thickness: f32, colour: [u8; 3]) {
    let half = thickness / 2.0;
    let m = radius + half + 1.0;
    let bounds = (centre.0 - m, centre.1 - m, centre.0 + m, centre.1 + m);
    paint(rgb, bounds, colour, |px, py| {
        ((px - centre.0).hypot(py - centre.1) - radius).abs() - half
    });
}

/// An arrow from `from` to `to` (pixel-centre coordinates) with a two-stroke head at `to`.
/// Non-finite input or a non-positive thickness draws nothing; a zero-length arrow is a dot.
pub fn arrow(
    rgb: &mut RgbImage,
    from: (f32, f32),
    to: (f32, f32),
    colour: [u8; 3],
    thickness: f32,
) {
    let finite = [from.0, from.1, to.0, to.1, thickness]
        .iter()
        .all(|v| v.is_finite());
    if !finite || thickness <= 0.0 {
        return;
    }
    let (dx, dy) = (to.0 - from.0, to.1 - from.1);
    let length = dx.hypot(dy);
    if length < 0.5 {
        disc(rgb, to, thickness.max(1.0), colour);
        return;
    }
    line(rgb, from, to, colour, thickness);
    let head = (length * 0.35).min(4.0 + 5.0 * thickness);
    let (ux, uy) = (dx / length, dy / length);
    let angle = 28.0_f32.to_radians();
    let (sin, cos) = angle.sin_cos();
    for side in [-1.0_f32, 1.0] {
        // Rotate the backwards direction by ±angle.
        let (bx, by) = (-ux, -uy);
        let rx = bx * cos - side * by * sin;
        let ry = side * bx * sin + by * cos;
        line(
            rgb,
            to,
            (to.0 + rx * head, to.1 + ry * head),
            colour,
            thickness,
        );
    }
}

/// Height of a line of text at `scale` 1, in pixels.
pub const TEXT_HEIGHT: i64 = 7;

/// Width in pixels of `s` drawn at `scale` (6 pixels a character at scale 1).
pub fn text_width(s: &str, scale: i64) -> i64 {
    s.chars().count() as i64 * 6 * scale
}

/// Draws `s` with the 5x7 font, each font pixel `scale` pixels square, top-left at (x, y);
/// characters the font lacks are left blank.
pub fn text(img: &mut RgbImage, (x, y): (i64, i64), s: &str, scale: i64, colour: [u8; 3]) {
    for (i, c) in s.chars().enumerate() {
        let Some(rows) = glyph(c) else { continue };
        let cx = x + i as i64 * 6 * scale;
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..5 {
                if bits & (0b10000 >> col) != 0 {
                    let (px, py) = (cx + col * scale, y + r as i64 * scale);
                    fill_rect(img, (px, py), (px + scale, py + scale), colour);
                }
            }
        }
    }
}

/// Rows (5 bits, most significant on the left) of the characters pictures write.
fn glyph(c: char) -> Option<[u8; 7]> {
    Some(match c {
        '0' => [14, 17, 19, 21, 25, 17, 14],
        '1' => [4, 12, 4, 4, 4, 4, 14],
        '2' => [14, 17, 1, 2, 4, 8, 31],
        '3' => [31, 2, 4, 2, 1, 17, 14],
        '4' => [2, 6, 10, 18, 31, 2, 2],
        '5' => [31, 16, 30, 1, 1, 17, 14],
        '6' => [6, 8, 16, 30, 17, 17, 14],
        '7' => [31, 1, 2, 4, 8, 8, 8],
        '8' => [14, 17, 17, 14, 17, 17, 14],
        '9' => [14, 17, 17, 15, 1, 2, 12],
        '%' => [24, 25, 2, 4, 8, 19, 3],
        '(' => [2, 4, 8, 8, 8, 4, 2],
        ')' => [8, 4, 2, 2, 2, 4, 8],
        '.' => [0, 0, 0, 0, 0, 12, 12],
        '-' => [0, 0, 0, 31, 0, 0, 0],
        '=' => [0, 0, 31, 0, 31, 0, 0],
        'A' => [14, 17, 17, 31, 17, 17, 17],
        'B' => [30, 17, 17, 30, 17, 17, 30],
        'C' => [14, 17, 16, 16, 16, 17, 14],
        'D' => [28, 18, 17, 17, 17, 18, 28],
        'E' => [31, 16, 16, 30, 16, 16, 31],
        'I' => [14, 4, 4, 4, 4, 4, 14],
        'L' => [16, 16, 16, 16, 16, 16, 31],
        'M' => [17, 27, 21, 21, 17, 17, 17],
        'N' => [17, 17, 25, 21, 19, 17, 17],
        'O' => [14, 17, 17, 17, 17, 17, 14],
        'P' => [30, 17, 17, 30, 16, 16, 16],
        'R' => [30, 17, 17, 30, 20, 18, 17],
        'S' => [15, 16, 16, 14, 1, 1, 30],
        'T' => [31, 4, 4, 4, 4, 4, 4],
        'U' => [17, 17, 17, 17, 17, 17, 14],
        'V' => [17, 17, 17, 17, 17, 10, 4],
        'W' => [17, 17, 17, 21, 21, 21, 10],
        'a' => [0, 0, 14, 1, 15, 17, 15],
        'c' => [0, 0, 14, 16, 16, 17, 14],
        'd' => [1, 1, 13, 19, 17, 17, 15],
        'e' => [0, 0, 14, 17, 31, 16, 14],
        'h' => [16, 16, 22, 25, 17, 17, 17],
        'i' => [4, 0, 12, 4, 4, 4, 14],
        'l' => [12, 4, 4, 4, 4, 4, 14],
        'm' => [0, 0, 26, 21, 21, 17, 17],
        'n' => [0, 0, 22, 25, 17, 17, 17],
        'o' => [0, 0, 14, 17, 17, 17, 14],
        'p' => [0, 0, 30, 17, 30, 16, 16],
        'r' => [0, 0, 22, 25, 16, 16, 16],
        's' => [0, 0, 14, 16, 14, 1, 30],
        't' => [8, 8, 28, 8, 8, 9, 6],
        'u' => [0, 0, 17, 17, 17, 19, 13],
        'v' => [0, 0, 17, 17, 17, 10, 4],
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrow_colours_its_shaft_and_head_and_survives_bad_input() {
        let mut img = RgbImage::new(50, 50);
        arrow(&mut img, (5.0, 25.0), (45.0, 25.0), [255, 0, 0], 3.0);
        assert_eq!(img.get_pixel(25, 25).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(25, 10).0, [0, 0, 0]);
        // The head strokes go back and to both sides from the tip.
        assert_eq!(img.get_pixel(41, 23).0[0], 255);
        assert_eq!(img.get_pixel(41, 27).0[0], 255);
        // Degenerate and hostile input must not panic.
        arrow(&mut img, (10.0, 10.0), (10.0, 10.0), [0, 255, 0], 2.0);
        assert_eq!(img.get_pixel(10, 10).0, [0, 255, 0]);
        arrow(&mut img, (f32::NAN, 0.0), (1.0, 1.0), [1, 1, 1], 2.0);
        arrow(&mut img, (-1e30, -1e30), (1e30, 1e30), [0, 0, 255], 1.0);
        arrow(&mut img, (0.0, 0.0), (10.0, 0.0), [1, 1, 1], -1.0);
        arrow(
            &mut RgbImage::new(0, 0),
            (0.0, 0.0),
            (3.0, 3.0),
            [1, 1, 1],
            1.0,
        );
    }

    #[test]
    fn text_clips_and_thin_lines_keep_their_colour() {
        let mut img = RgbImage::new(30, 10);
        text(&mut img, (-3, -2), "10%", 1, [9, 9, 9]);
        text(&mut img, (0, 0), "loss", 1, [7, 7, 7]);
        assert!(img.pixels().any(|p| p.0 == [7, 7, 7]), "lowercase drawn");
        assert_eq!(text_width("loss", 2), 48);
        thin_line(&mut img, (0.0, 9.0), (29.0, 0.0), [200, 1, 1]);
        let exact = img.pixels().filter(|p| p.0 == [200, 1, 1]).count();
        assert!(exact >= 28, "one exact pixel per column: {exact}");
        thin_line(&mut img, (f64::NAN, 0.0), (1e300, 0.0), [1, 1, 1]);
        assert!(!img.pixels().any(|p| p.0 == [1, 1, 1]));
    }
}
