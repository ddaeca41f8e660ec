//! Pictures of a scene and its forecasts, as PNG or SVG: the map by element kind (lane boundaries by
//! mark type), agents by type with their history, each forecast's K modes with probability as opacity
//! and the most likely one emphasised, what really happened where the scene has a future, and a scale
//! bar.
//!
//! [`compose`] lays a picture out once, as shapes in pixel coordinates ([`Picture`]); the raster
//! ([`Raster`], PNG) and the SVG writer draw that same list, so both formats show the same thing.
//! Nothing here depends on serving: forecasts come in as [`SceneForecasts`], whoever made them.

mod compose;
mod raster;
pub mod style;
mod svg;
mod text;
mod view;

use std::path::{Path, PathBuf};

pub use compose::{compose, Options};
pub use raster::Raster;
pub use view::{View, Window};

pub use crate::eval::evaluate::SceneForecasts;
use style::Color;

/// Why a picture could not be made or written.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("{0}: the picture's file name must end in .png or .svg")]
    Format(PathBuf),
    #[error("{path}: cannot write: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("no agent {0:?} in the scene")]
    UnknownAgent(String),
    #[error("agent {0:?} has no observed state to centre the picture on")]
    NotObserved(String),
    #[error("the forecast of agent {agent:?}: {problem}")]
    Forecast { agent: String, problem: String },
    #[error("a picture {width} px wide: the width must be between {min} and {max} px", min = Options::MIN_WIDTH, max = Options::MAX_WIDTH)]
    Size { width: u32 },
    #[error("a window of {0} m: give at least 1 m")]
    Window(f64),
    #[error("cannot encode the PNG: {0}")]
    Encode(String),
    #[error("not a PNG picture: {0}")]
    Decode(String),
}

/// The file formats a picture is written in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Png,
    Svg,
}

impl Format {
    /// From the file name's extension (case-insensitive).
    pub fn of_path(path: &Path) -> Result<Format, RenderError> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .as_deref()
        {
            Some("png") => Ok(Format::Png),
            Some("svg") => Ok(Format::Svg),
            _ => Err(RenderError::Format(path.to_path_buf())),
        }
    }
}

/// A stroke: colour (with opacity), width in pixels and an optional dash pattern (pixels on, off).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Stroke {
    color: Color,
    width: f32,
    dash: Option<[f32; 2]>,
}

impl Stroke {
    fn solid(color: Color, width: f32) -> Self {
        Stroke {
            color,
            width,
            dash: None,
        }
    }

    fn dashed(color: Color, width: f32, dash: [f32; 2]) -> Self {
        Stroke {
            color,
            width,
            dash: Some(dash),
        }
    }
}

/// One thing drawn, in pixel coordinates.
#[derive(Clone, Debug, PartialEq)]
enum Shape {
    /// An open polyline (at least two points).
    Line {
        points: Vec<[f32; 2]>,
        stroke: Stroke,
    },
    /// A closed, filled polygon (at least three points), optionally outlined.
    Polygon {
        points: Vec<[f32; 2]>,
        fill: Color,
        outline: Option<Stroke>,
    },
    Disc {
        center: [f32; 2],
        radius: f32,
        fill: Color,
        outline: Option<Stroke>,
    },
    /// One line of text; `at` is the left end of its baseline, `size` the font size in pixels.
    Text {
        at: [f32; 2],
        text: String,
        size: f32,
        color: Color,
    },
}

/// A laid-out picture: its view (the world → pixel transform) and the shapes, bottom first.
#[derive(Clone, Debug, PartialEq)]
pub struct Picture {
    view: View,
    background: Color,
    shapes: Vec<Shape>,
}

impl Picture {
    /// The transform from world metres to this picture's pixels.
    pub fn view(&self) -> &View {
        &self.view
    }

    pub fn rasterize(&self) -> Result<Raster, RenderError> {
        raster::draw(self)
    }

    pub fn to_png(&self) -> Result<Vec<u8>, RenderError> {
        self.rasterize()?.encode_png()
    }

    pub fn to_svg(&self) -> String {
        svg::write(self)
    }

    /// Writes the picture to `path`, as PNG or SVG by its extension.
    pub fn write(&self, path: &Path) -> Result<(), RenderError> {
        let bytes = match Format::of_path(path)? {
            Format::Png => self.to_png()?,
            Format::Svg => self.to_svg().into_bytes(),
        };
        std::fs::write(path, bytes).map_err(|source| RenderError::Write {
            path: path.to_path_buf(),
            source,
        })
    }
}
