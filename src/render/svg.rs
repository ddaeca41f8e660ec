//! Writes a [`Picture`] as SVG: one element per shape, coordinates to a tenth of a pixel.

use std::fmt::Write;

use super::style::Color;
use super::{text, Picture, Shape, Stroke};

/// A number with at most one decimal, without a trailing `.0`.
fn num(v: f32) -> String {
    let r = (v * 10.0).round() / 10.0;
    if r == r.trunc() {
        format!("{}", r as i64)
    } else {
        format!("{r:.1}")
    }
}

fn points(ps: &[[f32; 2]]) -> String {
    let mut s = String::with_capacity(ps.len() * 12);
    for (i, p) in ps.iter().enumerate() {
        if i > 0 {
            s.push(' ');
        }
        s.push_str(&num(p[0]));
        s.push(',');
        s.push_str(&num(p[1]));
    }
    s
}

fn opacity(name: &str, c: Color) -> String {
    if c.a >= 1.0 {
        String::new()
    } else {
        format!(" {name}=\"{:.3}\"", c.a)
    }
}

fn fill(c: Color) -> String {
    format!("fill=\"{}\"{}", c.hex(), opacity("fill-opacity", c))
}

fn stroke(s: &Stroke) -> String {
    let mut out = format!(
        "stroke=\"{}\"{} stroke-width=\"{}\" stroke-linejoin=\"round\"",
        s.color.hex(),
        opacity("stroke-opacity", s.color),
        num(s.width)
    );
    match s.dash {
        Some([on, off]) => {
            let _ = write!(out, " stroke-dasharray=\"{} {}\"", num(on), num(off));
        }
        None => out.push_str(" stroke-linecap=\"round\""),
    }
    out
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

pub(super) fn write(picture: &Picture) -> String {
    let v = picture.view;
    let mut out = String::new();
    // Writing into a String cannot fail.
    let _ = writeln!(
        out,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\">",
        w = v.width,
        h = v.height
    );
    let _ = writeln!(
        out,
        "<rect width=\"{}\" height=\"{}\" {}/>",
        v.width,
        v.height,
        fill(picture.background)
    );
    for shape in &picture.shapes {
        let _ = match shape {
            Shape::Line {
                points: p,
                stroke: s,
            } => writeln!(
                out,
                "<polyline points=\"{}\" fill=\"none\" {}/>",
                points(p),
                stroke(s)
            ),
            Shape::Polygon {
                points: p,
                fill: f,
                outline,
            } => writeln!(
                out,
                "<polygon points=\"{}\" {}{}/>",
                points(p),
                fill(*f),
                outline
                    .map(|s| format!(" {}", stroke(&s)))
                    .unwrap_or_default()
            ),
            Shape::Disc {
                center,
                radius,
                fill: f,
                outline,
            } => writeln!(
                out,
                "<circle cx=\"{}\" cy=\"{}\" r=\"{}\" {}{}/>",
                num(center[0]),
                num(center[1]),
                num(*radius),
                fill(*f),
                outline
                    .map(|s| format!(" {}", stroke(&s)))
                    .unwrap_or_default()
            ),
            Shape::Text {
                at,
                text: t,
                size,
                color,
            } => writeln!(
                out,
                "<text x=\"{}\" y=\"{}\" font-family=\"{}\" font-size=\"{}\" {}>{}</text>",
                num(at[0]),
                num(at[1]),
                text::SVG_FAMILY,
                num(*size),
                fill(*color),
                escape(t)
            ),
        };
    }
    out.push_str("</svg>\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_are_short_and_text_is_escaped() {
        assert_eq!(num(3.0), "3");
        assert_eq!(num(2.04), "2");
        assert_eq!(num(-1.26), "-1.3");
        assert_eq!(escape("a<b & c>"), "a&lt;b &amp; c&gt;");
    }
}
