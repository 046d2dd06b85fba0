//! The SVG back end: the items of a [`Scene`] as SVG elements.

use crate::scene::{Anchor, Clip, Color, Scene, Shape, Stroke};
use base64::Engine as _;
use std::fmt::Write as _;

fn f(v: f32) -> String {
    // Two decimals are a hundredth of a pixel: invisible, and keep big plots small.
    let s = format!("{v:.2}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".to_string()
    } else {
        s.to_string()
    }
}

fn paint_attrs(fill: Option<Color>, stroke: Option<Stroke>) -> String {
    let mut s = String::new();
    match fill {
        Some(c) => {
            let _ = write!(s, r#" fill="{}""#, c.hex());
            if c.a != 255 {
                let _ = write!(s, r#" fill-opacity="{:.3}""#, c.a as f32 / 255.0);
            }
        }
        None => s.push_str(r#" fill="none""#),
    }
    if let Some(st) = stroke {
        let _ = write!(s, r#" stroke="{}" stroke-width="{}""#, st.color.hex(), f(st.width));
        if st.color.a != 255 {
            let _ = write!(s, r#" stroke-opacity="{:.3}""#, st.color.a as f32 / 255.0);
        }
    }
    s
}

fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            _ => out.push(c),
        }
    }
    out
}

fn png_data_uri(image: &image::RgbImage) -> String {
    let mut bytes = Vec::new();
    // Encoding an in-memory RGB8 image cannot fail short of running out of memory.
    let _ = image.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png);
    format!("data:image/png;base64,{}", base64::engine::general_purpose::STANDARD.encode(bytes))
}

/// Writes `scene` as an SVG document.
pub fn to_svg(scene: &Scene) -> String {
    let mut out = String::with_capacity(256 + 64 * scene.items.len());
    let _ = writeln!(
        out,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}">"#,
        w = scene.width,
        h = scene.height
    );
    if !scene.clips.is_empty() {
        out.push_str("<defs>\n");
        for (i, clip) in scene.clips.iter().enumerate() {
            let shape = match *clip {
                Clip::Ellipse { cx, cy, rx, ry } => {
                    format!(r#"<ellipse cx="{}" cy="{}" rx="{}" ry="{}"/>"#, f(cx), f(cy), f(rx), f(ry))
                }
                Clip::Rect { x, y, w, h } => {
                    format!(r#"<rect x="{}" y="{}" width="{}" height="{}"/>"#, f(x), f(y), f(w), f(h))
                }
            };
            let _ = writeln!(out, r#"<clipPath id="clip{i}">{shape}</clipPath>"#);
        }
        out.push_str("</defs>\n");
    }
    let _ = writeln!(
        out,
        r#"<rect x="0" y="0" width="{}" height="{}" fill="{}"/>"#,
        scene.width,
        scene.height,
        scene.background.hex()
    );
    for item in &scene.items {
        let mut extra = String::new();
        if let Some(c) = item.clip {
            let _ = write!(extra, r#" clip-path="url(#clip{c})""#);
        }
        if let Some(class) = item.class {
            let _ = write!(extra, r#" class="{class}""#);
        }
        match &item.shape {
            Shape::Circle { cx, cy, r, fill, stroke } => {
                let _ = writeln!(
                    out,
                    r#"<circle cx="{}" cy="{}" r="{}"{}{extra}/>"#,
                    f(*cx),
                    f(*cy),
                    f(*r),
                    paint_attrs(*fill, *stroke)
                );
            }
            Shape::Ellipse { cx, cy, rx, ry, fill, stroke } => {
                let _ = writeln!(
                    out,
                    r#"<ellipse cx="{}" cy="{}" rx="{}" ry="{}"{}{extra}/>"#,
                    f(*cx),
                    f(*cy),
                    f(*rx),
                    f(*ry),
                    paint_attrs(*fill, *stroke)
                );
            }
            Shape::Rect { x, y, w, h, fill, stroke } => {
                let _ = writeln!(
                    out,
                    r#"<rect x="{}" y="{}" width="{}" height="{}"{}{extra}/>"#,
                    f(*x),
                    f(*y),
                    f(*w),
                    f(*h),
                    paint_attrs(*fill, *stroke)
                );
            }
            Shape::Path { points, closed, fill, stroke } => {
                if points.is_empty() {
                    continue;
                }
                let mut d = String::with_capacity(points.len() * 14);
                for (i, &(x, y)) in points.iter().enumerate() {
                    let _ = write!(d, "{}{} {}", if i == 0 { "M" } else { "L" }, f(x), f(y));
                }
                if *closed {
                    d.push('Z');
                }
                let _ =
                    writeln!(out, r#"<path d="{d}"{} stroke-linejoin="round"{extra}/>"#, paint_attrs(*fill, *stroke));
            }
            Shape::Image { x, y, w, h, image } => {
                let _ = writeln!(
                    out,
                    r#"<image x="{}" y="{}" width="{}" height="{}" preserveAspectRatio="none" href="{}"{extra}/>"#,
                    f(*x),
                    f(*y),
                    f(*w),
                    f(*h),
                    png_data_uri(image)
                );
            }
            Shape::Text { x, y, px, anchor, text, color } => {
                let width = crate::scene::text_width(text, *px);
                let left = match anchor {
                    Anchor::Start => *x,
                    Anchor::Middle => x - width / 2.0,
                    Anchor::End => x - width,
                };
                // The baseline of the 8×8 font sits one glyph row above the cell's bottom;
                // textLength makes a proportional SVG font occupy the bitmap text's width.
                let baseline = y + px * 0.375;
                let _ = writeln!(
                    out,
                    r#"<text x="{}" y="{}" font-family="DejaVu Sans Mono, Menlo, Consolas, monospace" font-size="{}" textLength="{}" lengthAdjust="spacingAndGlyphs" fill="{}"{extra}>{}</text>"#,
                    f(left),
                    f(baseline),
                    f(*px),
                    f(width),
                    color.hex(),
                    escape(text)
                );
            }
        }
    }
    out.push_str("</svg>\n");
    out
}

// Here rather than in `scene`, so that the scene knows nothing of its back ends.
impl Scene {
    /// The scene as an SVG document.
    pub fn to_svg(&self) -> String {
        to_svg(self)
    }
}
