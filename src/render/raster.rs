//! Draws a [`Picture`] into pixels (anti-aliased, tiny-skia) and encodes them as PNG.

use tiny_skia::{FillRule, LineCap, LineJoin, Paint, PathBuilder, Pixmap, StrokeDash, Transform};

use super::style::Color;
use super::{text, Picture, RenderError, Shape, Stroke};

/// The pixels of a picture.
pub struct Raster {
    pixmap: Pixmap,
}

impl Raster {
    pub fn width(&self) -> u32 {
        self.pixmap.width()
    }

    pub fn height(&self) -> u32 {
        self.pixmap.height()
    }

    /// The colour of pixel `(x, y)` as straight (not premultiplied) RGBA, `None` outside the picture.
    pub fn pixel(&self, x: u32, y: u32) -> Option<[u8; 4]> {
        let c = self.pixmap.pixel(x, y)?.demultiply();
        Some([c.red(), c.green(), c.blue(), c.alpha()])
    }

    pub fn encode_png(&self) -> Result<Vec<u8>, RenderError> {
        self.pixmap
            .encode_png()
            .map_err(|e| RenderError::Encode(e.to_string()))
    }

    pub fn decode_png(bytes: &[u8]) -> Result<Raster, RenderError> {
        Pixmap::decode_png(bytes)
            .map(|pixmap| Raster { pixmap })
            .map_err(|e| RenderError::Decode(e.to_string()))
    }
}

fn paint(color: Color) -> Paint<'static> {
    let mut paint = Paint::default();
    paint.set_color_rgba8(color.r, color.g, color.b, (color.a * 255.0).round() as u8);
    paint.anti_alias = true;
    paint
}

fn polyline(points: &[[f32; 2]], close: bool) -> Option<tiny_skia::Path> {
    let (first, rest) = points.split_first()?;
    let mut b = PathBuilder::new();
    b.move_to(first[0], first[1]);
    for p in rest {
        b.line_to(p[0], p[1]);
    }
    if close {
        b.close();
    }
    b.finish()
}

fn stroke_path(pixmap: &mut Pixmap, path: &tiny_skia::Path, s: &Stroke) {
    let stroke = tiny_skia::Stroke {
        width: s.width,
        line_cap: if s.dash.is_some() {
            LineCap::Butt
        } else {
            LineCap::Round
        },
        line_join: LineJoin::Round,
        dash: s
            .dash
            .and_then(|[on, off]| StrokeDash::new(vec![on, off], 0.0)),
        ..tiny_skia::Stroke::default()
    };
    pixmap.stroke_path(path, &paint(s.color), &stroke, Transform::identity(), None);
}

pub(super) fn draw(picture: &Picture) -> Result<Raster, RenderError> {
    let view = picture.view;
    let mut pixmap =
        Pixmap::new(view.width, view.height).ok_or(RenderError::Size { width: view.width })?;
    let bg = picture.background;
    pixmap.fill(tiny_skia::Color::from_rgba8(
        bg.r,
        bg.g,
        bg.b,
        (bg.a * 255.0).round() as u8,
    ));
    for shape in &picture.shapes {
        match shape {
            Shape::Line { points, stroke } => {
                if let Some(path) = polyline(points, false) {
                    stroke_path(&mut pixmap, &path, stroke);
                }
            }
            Shape::Polygon {
                points,
                fill,
                outline,
            } => {
                if let Some(path) = polyline(points, true) {
                    pixmap.fill_path(
                        &path,
                        &paint(*fill),
                        FillRule::Winding,
                        Transform::identity(),
                        None,
                    );
                    if let Some(s) = outline {
                        stroke_path(&mut pixmap, &path, s);
                    }
                }
            }
            Shape::Disc {
                center,
                radius,
                fill,
                outline,
            } => {
                if let Some(path) = PathBuilder::from_circle(center[0], center[1], *radius) {
                    pixmap.fill_path(
                        &path,
                        &paint(*fill),
                        FillRule::Winding,
                        Transform::identity(),
                        None,
                    );
                    if let Some(s) = outline {
                        stroke_path(&mut pixmap, &path, s);
                    }
                }
            }
            Shape::Text {
                at,
                text,
                size,
                color,
            } => {
                if let Some(path) = text::path(text, *at, *size) {
                    pixmap.fill_path(
                        &path,
                        &paint(*color),
                        FillRule::Winding,
                        Transform::identity(),
                        None,
                    );
                }
            }
        }
    }
    Ok(Raster { pixmap })
}
