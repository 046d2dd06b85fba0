//! The PNG back end: a [`Scene`] rasterised with `tiny-skia`.

use crate::scene::{Anchor, Clip, Color, Scene, Shape, Stroke};
use image::RgbaImage;
use tiny_skia::{FillRule, FilterQuality, Mask, Paint, Path, PathBuilder, Pixmap, PixmapPaint, Rect, Transform};

fn paint(color: Color) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(color.r, color.g, color.b, color.a);
    p.anti_alias = true;
    p
}

fn fill_and_stroke(pm: &mut Pixmap, path: &Path, fill: Option<Color>, stroke: Option<Stroke>, mask: Option<&Mask>) {
    if let Some(c) = fill {
        pm.fill_path(path, &paint(c), FillRule::Winding, Transform::identity(), mask);
    }
    if let Some(s) = stroke {
        let st = tiny_skia::Stroke { width: s.width, ..tiny_skia::Stroke::default() };
        pm.stroke_path(path, &paint(s.color), &st, Transform::identity(), mask);
    }
}

fn clip_mask(clip: &Clip, width: u32, height: u32) -> Option<Mask> {
    let mut mask = Mask::new(width, height)?;
    let path = match *clip {
        Clip::Ellipse { cx, cy, rx, ry } => {
            PathBuilder::from_oval(Rect::from_xywh(cx - rx, cy - ry, 2.0 * rx, 2.0 * ry)?)?
        }
        Clip::Rect { x, y, w, h } => PathBuilder::from_rect(Rect::from_xywh(x, y, w, h)?),
    };
    mask.fill_path(&path, FillRule::Winding, true, Transform::identity());
    Some(mask)
}

/// Looks a character up in the embedded 8×8 font (rows top to bottom, bit 0 = leftmost).
fn glyph(c: char) -> [u8; 8] {
    let code = c as u32;
    match code {
        0x20..=0x7e => font8x8::legacy::BASIC_LEGACY[code as usize],
        0xa0..=0xff => font8x8::legacy::LATIN_LEGACY[(code - 0xa0) as usize],
        _ => font8x8::legacy::BASIC_LEGACY[b'?' as usize],
    }
}

fn draw_text(pm: &mut Pixmap, x: f32, y: f32, px: f32, anchor: Anchor, text: &str, color: Color) {
    let scale = (px / 8.0).round().max(1.0) as i32;
    let cell = 8 * scale;
    let n = text.chars().count() as i32;
    let width = (n * cell) as f32;
    let left = match anchor {
        Anchor::Start => x,
        Anchor::Middle => x - width / 2.0,
        Anchor::End => x - width,
    }
    .round() as i32;
    let top = (y - cell as f32 / 2.0).round() as i32;
    let mut p = paint(color);
    // Glyph pixels are whole pixel squares: no anti-aliasing, or the font would blur.
    p.anti_alias = false;
    for (k, c) in text.chars().enumerate() {
        let rows = glyph(c);
        let gx = left + k as i32 * cell;
        for (row, bits) in rows.iter().enumerate() {
            // Runs of set bits become one rectangle each.
            let mut col = 0;
            while col < 8 {
                if bits & (1 << col) == 0 {
                    col += 1;
                    continue;
                }
                let start = col;
                while col < 8 && bits & (1 << col) != 0 {
                    col += 1;
                }
                if let Some(rect) = Rect::from_xywh(
                    (gx + start * scale) as f32,
                    (top + row as i32 * scale) as f32,
                    ((col - start) * scale) as f32,
                    scale as f32,
                ) {
                    pm.fill_rect(rect, &p, Transform::identity(), None);
                }
            }
        }
    }
}

fn draw_image(pm: &mut Pixmap, x: f32, y: f32, w: f32, h: f32, image: &image::RgbImage, mask: Option<&Mask>) {
    let (iw, ih) = image.dimensions();
    let Some(mut src) = Pixmap::new(iw, ih) else { return };
    for (dst, px) in src.data_mut().chunks_exact_mut(4).zip(image.pixels()) {
        dst.copy_from_slice(&[px[0], px[1], px[2], 255]);
    }
    let t = Transform::from_row(w / iw as f32, 0.0, 0.0, h / ih as f32, x, y);
    let paint = PixmapPaint { quality: FilterQuality::Bilinear, ..PixmapPaint::default() };
    pm.draw_pixmap(0, 0, src.as_ref(), &paint, t, mask);
}

/// Rasterises `scene` into an RGBA image.
pub fn render(scene: &Scene) -> RgbaImage {
    let (w, h) = (scene.width, scene.height);
    let mut pm = Pixmap::new(w, h).expect("Scene::new keeps the size non-zero");
    let bg = scene.background;
    pm.fill(tiny_skia::Color::from_rgba8(bg.r, bg.g, bg.b, bg.a));
    let masks: Vec<Option<Mask>> = scene.clips.iter().map(|c| clip_mask(c, w, h)).collect();
    for item in &scene.items {
        let mask = item.clip.and_then(|i| masks.get(i)).and_then(|m| m.as_ref());
        match &item.shape {
            Shape::Circle { cx, cy, r, fill, stroke } => {
                if let Some(path) = PathBuilder::from_circle(*cx, *cy, *r) {
                    fill_and_stroke(&mut pm, &path, *fill, *stroke, mask);
                }
            }
            Shape::Ellipse { cx, cy, rx, ry, fill, stroke } => {
                if let Some(path) =
                    Rect::from_xywh(cx - rx, cy - ry, 2.0 * rx, 2.0 * ry).and_then(PathBuilder::from_oval)
                {
                    fill_and_stroke(&mut pm, &path, *fill, *stroke, mask);
                }
            }
            Shape::Rect { x, y, w, h, fill, stroke } => {
                if let Some(rect) = Rect::from_xywh(*x, *y, *w, *h) {
                    fill_and_stroke(&mut pm, &PathBuilder::from_rect(rect), *fill, *stroke, mask);
                }
            }
            Shape::Path { points, closed, fill, stroke } => {
                let mut pb = PathBuilder::new();
                for (i, &(x, y)) in points.iter().enumerate() {
                    if i == 0 {
                        pb.move_to(x, y);
                    } else {
                        pb.line_to(x, y);
                    }
                }
                if *closed {
                    pb.close();
                }
                if let Some(path) = pb.finish() {
                    fill_and_stroke(&mut pm, &path, *fill, *stroke, mask);
                }
            }
            Shape::Image { x, y, w, h, image } => draw_image(&mut pm, *x, *y, *w, *h, image, mask),
            Shape::Text { x, y, px, anchor, text, color } => draw_text(&mut pm, *x, *y, *px, *anchor, text, *color),
        }
    }
    let data = pm.take_demultiplied();
    RgbaImage::from_raw(w, h, data).expect("tiny-skia pixmaps are width·height·4 bytes")
}

// Here rather than in `scene`, so that the scene knows nothing of its back ends.
impl Scene {
    /// Rasterises the scene (anti-aliased) into an RGBA image.
    pub fn render(&self) -> image::RgbaImage {
        render(self)
    }
}
