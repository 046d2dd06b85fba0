//! The display list every plot is built as, and its two back ends.
//!
//! A plot is first laid out as a [`Scene`] in pixel coordinates (origin top left, y down);
//! [`Scene::render`] rasterises it with `tiny-skia` (anti-aliased) and [`Scene::to_svg`]
//! writes the same items as SVG elements, so the PNG and the SVG of a plot always agree.

use image::RgbImage;

/// An 8-bit RGBA colour (not premultiplied).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Color {
    /// Red.
    pub r: u8,
    /// Green.
    pub g: u8,
    /// Blue.
    pub b: u8,
    /// Opacity, 255 = opaque.
    pub a: u8,
}

impl Color {
    /// An opaque colour.
    pub const fn rgb(r: u8, g: u8, b: u8) -> Color {
        Color { r, g, b, a: 255 }
    }
    /// An opaque colour from `[r, g, b]`.
    pub const fn from_rgb8(c: [u8; 3]) -> Color {
        Color::rgb(c[0], c[1], c[2])
    }
    /// Opaque white.
    pub const WHITE: Color = Color::rgb(255, 255, 255);
    /// Opaque black.
    pub const BLACK: Color = Color::rgb(0, 0, 0);

    /// `#rrggbb`.
    pub fn hex(&self) -> String {
        format!("#{:02x}{:02x}{:02x}", self.r, self.g, self.b)
    }
}

/// An outline: colour and width in pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stroke {
    /// Line colour.
    pub color: Color,
    /// Line width in pixels.
    pub width: f32,
}

/// Horizontal alignment of a text item relative to its anchor point.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Anchor {
    /// The text starts at x.
    Start,
    /// The text is centred on x.
    Middle,
    /// The text ends at x.
    End,
}

/// One drawable thing.
#[derive(Clone, Debug)]
pub enum Shape {
    /// A circle, filled and/or outlined.
    Circle {
        /// Centre x.
        cx: f32,
        /// Centre y.
        cy: f32,
        /// Radius.
        r: f32,
        /// Fill colour.
        fill: Option<Color>,
        /// Outline.
        stroke: Option<Stroke>,
    },
    /// An axis-aligned ellipse.
    Ellipse {
        /// Centre x.
        cx: f32,
        /// Centre y.
        cy: f32,
        /// Horizontal semi-axis.
        rx: f32,
        /// Vertical semi-axis.
        ry: f32,
        /// Fill colour.
        fill: Option<Color>,
        /// Outline.
        stroke: Option<Stroke>,
    },
    /// An axis-aligned rectangle.
    Rect {
        /// Left.
        x: f32,
        /// Top.
        y: f32,
        /// Width.
        w: f32,
        /// Height.
        h: f32,
        /// Fill colour.
        fill: Option<Color>,
        /// Outline.
        stroke: Option<Stroke>,
    },
    /// A polyline or polygon.
    Path {
        /// Vertices.
        points: Vec<(f32, f32)>,
        /// Whether the last vertex joins the first.
        closed: bool,
        /// Fill colour (closed paths).
        fill: Option<Color>,
        /// Outline.
        stroke: Option<Stroke>,
    },
    /// A raster image scaled into a box (bilinear).
    Image {
        /// Left.
        x: f32,
        /// Top.
        y: f32,
        /// Width.
        w: f32,
        /// Height.
        h: f32,
        /// The pixels.
        image: RgbImage,
    },
    /// A line of text in the embedded 8×8 bitmap font.
    Text {
        /// Anchor x (see `anchor`).
        x: f32,
        /// Vertical centre of the text.
        y: f32,
        /// Glyph height in pixels; the raster back end rounds it to a multiple of 8.
        px: f32,
        /// Horizontal alignment.
        anchor: Anchor,
        /// The text (ASCII and Latin-1; other characters draw as `?`).
        text: String,
        /// Colour.
        color: Color,
    },
}

/// A shape with an optional clip region and an optional class name (kept in the SVG as
/// `class="…"`, so that tools and tests can find the data points).
#[derive(Clone, Debug)]
pub struct Item {
    /// What to draw.
    pub shape: Shape,
    /// Index into [`Scene::clips`].
    pub clip: Option<usize>,
    /// SVG class name.
    pub class: Option<&'static str>,
}

/// A clip region.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Clip {
    /// Inside an axis-aligned ellipse.
    Ellipse {
        /// Centre x.
        cx: f32,
        /// Centre y.
        cy: f32,
        /// Horizontal semi-axis.
        rx: f32,
        /// Vertical semi-axis.
        ry: f32,
    },
    /// Inside an axis-aligned rectangle.
    Rect {
        /// Left.
        x: f32,
        /// Top.
        y: f32,
        /// Width.
        w: f32,
        /// Height.
        h: f32,
    },
}

/// A display list: a canvas size, a background and items drawn in order.
#[derive(Clone, Debug)]
pub struct Scene {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Background colour.
    pub background: Color,
    /// Clip regions referenced by items.
    pub clips: Vec<Clip>,
    /// Items, back to front.
    pub items: Vec<Item>,
}

impl Scene {
    /// An empty scene.
    pub fn new(width: u32, height: u32, background: Color) -> Scene {
        Scene { width: width.max(1), height: height.max(1), background, clips: Vec::new(), items: Vec::new() }
    }

    /// Adds a clip region and returns its index.
    pub fn add_clip(&mut self, clip: Clip) -> usize {
        self.clips.push(clip);
        self.clips.len() - 1
    }

    /// Appends an unclipped, unnamed shape.
    pub fn push(&mut self, shape: Shape) {
        self.items.push(Item { shape, clip: None, class: None });
    }

    /// Appends a shape with a clip region and a class name.
    pub fn push_with(&mut self, shape: Shape, clip: Option<usize>, class: Option<&'static str>) {
        self.items.push(Item { shape, clip, class });
    }

    /// Appends a line of text.
    pub fn text(&mut self, x: f32, y: f32, px: f32, anchor: Anchor, text: impl Into<String>, color: Color) {
        self.push(Shape::Text { x, y, px: snap_text_px(px), anchor, text: text.into(), color });
    }

    /// Appends a polyline.
    pub fn line(&mut self, points: Vec<(f32, f32)>, stroke: Stroke, clip: Option<usize>) {
        self.push_with(Shape::Path { points, closed: false, fill: None, stroke: Some(stroke) }, clip, None);
    }
}

/// Text sizes are whole multiples of the 8-pixel font so that the bitmap glyphs stay crisp;
/// both back ends use the snapped size.
pub fn snap_text_px(px: f32) -> f32 {
    ((px / 8.0).round().max(1.0)) * 8.0
}

/// Width in pixels of `text` at glyph height `px` (the font is monospaced, square cells).
pub fn text_width(text: &str, px: f32) -> f32 {
    text.chars().count() as f32 * px
}
