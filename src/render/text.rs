//! Text for the raster: glyph outlines of the Hack typeface (shipped inside the `epaint_default_fonts`
//! crate, so nothing is looked up on the machine) turned into filled paths. SVG names the same family
//! and lets the viewer draw it.

use std::sync::OnceLock;

use tiny_skia::PathBuilder;
use ttf_parser::{Face, OutlineBuilder};

/// The font family SVG asks for: Hack first, then look-alikes.
pub const SVG_FAMILY: &str = "Hack, 'DejaVu Sans Mono', monospace";

fn face() -> &'static Face<'static> {
    static FACE: OnceLock<Face<'static>> = OnceLock::new();
    FACE.get_or_init(|| {
        // A constant font that a unit test parses: it cannot fail at run time.
        Face::parse(epaint_default_fonts::HACK_REGULAR, 0).expect("the bundled Hack font parses")
    })
}

/// The advance width of `text` at `size` pixels.
pub fn width(text: &str, size: f32) -> f32 {
    let face = face();
    let scale = size / face.units_per_em() as f32;
    text.chars()
        .map(|c| {
            face.glyph_index(c)
                .and_then(|g| face.glyph_hor_advance(g))
                .unwrap_or(face.units_per_em() / 2) as f32
                * scale
        })
        .sum()
}

/// The outlines of `text` at `size` pixels with its baseline starting at `at`, or `None` when no
/// character has an outline (blank text).
pub fn path(text: &str, at: [f32; 2], size: f32) -> Option<tiny_skia::Path> {
    let face = face();
    let scale = size / face.units_per_em() as f32;
    let mut pen = Pen {
        builder: PathBuilder::new(),
        origin: at,
        scale,
    };
    for c in text.chars() {
        let Some(glyph) = face.glyph_index(c) else {
            pen.origin[0] += face.units_per_em() as f32 / 2.0 * scale;
            continue;
        };
        face.outline_glyph(glyph, &mut pen);
        pen.origin[0] += face.glyph_hor_advance(glyph).unwrap_or(0) as f32 * scale;
    }
    pen.builder.finish()
}

/// Font units (y up) → pixels (y down) at the pen position.
struct Pen {
    builder: PathBuilder,
    origin: [f32; 2],
    scale: f32,
}

impl Pen {
    fn at(&self, x: f32, y: f32) -> (f32, f32) {
        (
            self.origin[0] + x * self.scale,
            self.origin[1] - y * self.scale,
        )
    }
}

impl OutlineBuilder for Pen {
    fn move_to(&mut self, x: f32, y: f32) {
        let (x, y) = self.at(x, y);
        self.builder.move_to(x, y);
    }

    fn line_to(&mut self, x: f32, y: f32) {
        let (x, y) = self.at(x, y);
        self.builder.line_to(x, y);
    }

    fn quad_to(&mut self, x1: f32, y1: f32, x: f32, y: f32) {
        let (x1, y1) = self.at(x1, y1);
        let (x, y) = self.at(x, y);
        self.builder.quad_to(x1, y1, x, y);
    }

    fn curve_to(&mut self, x1: f32, y1: f32, x2: f32, y2: f32, x: f32, y: f32) {
        let (x1, y1) = self.at(x1, y1);
        let (x2, y2) = self.at(x2, y2);
        let (x, y) = self.at(x, y);
        self.builder.cubic_to(x1, y1, x2, y2, x, y);
    }

    fn close(&mut self) {
        self.builder.close();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bundled_font_has_outlines_and_is_monospaced() {
        let p = path("20 m", [10.0, 30.0], 12.0).expect("glyph outlines");
        let b = p.bounds();
        // Glyphs sit on the baseline: above y = 30, starting right of x = 10.
        assert!(
            b.top() < 30.0 && b.bottom() <= 30.5 && b.left() >= 10.0,
            "{b:?}"
        );
        assert!((width("iiii", 12.0) - width("MMMM", 12.0)).abs() < 1e-3);
        assert!(width("abc", 12.0) > 12.0);
        assert!(path("   ", [0.0, 0.0], 12.0).is_none());
    }
}
