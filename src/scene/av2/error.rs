//! [`Av2Error`]: everything that can go wrong reading or writing AV2 files. Every variant that comes from
//! a file names it, and the problem says which column, row, track or element is at fault.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum Av2Error {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: not a readable parquet file: {source}", path.display())]
    Parquet {
        path: PathBuf,
        source: parquet::errors::ParquetError,
    },
    #[error("{}: {source}", path.display())]
    Arrow {
        path: PathBuf,
        source: arrow_schema::ArrowError,
    },
    #[error("{}: not a valid AV2 map archive: {source}", path.display())]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{}: missing column `{column}`", path.display())]
    MissingColumn { path: PathBuf, column: &'static str },
    #[error("{}: column `{column}` has type {found}, expected {expected}", path.display())]
    ColumnType {
        path: PathBuf,
        column: &'static str,
        found: String,
        expected: &'static str,
    },
    /// A bad value in one cell (`row` counts from 0 over the whole file).
    #[error("{}: row {row}, column `{column}`: {problem}", path.display())]
    Value {
        path: PathBuf,
        row: usize,
        column: &'static str,
        problem: String,
    },
    #[error("{}: track {track:?} has two rows for timestep {timestep} (rows {first_row} and {row})", path.display())]
    DuplicateState {
        path: PathBuf,
        track: String,
        timestep: usize,
        first_row: usize,
        row: usize,
    },
    /// A file or folder whose content as a whole is wrong (no rows, a map element without points,
    /// a scenario folder without its two files …).
    #[error("{}: {problem}", path.display())]
    Content { path: PathBuf, problem: String },
    /// A scene that the AV2 format cannot express (no focal agent, a lane without boundaries …).
    #[error("cannot write scene as AV2: {problem}")]
    Unwritable { problem: String },
}

impl Av2Error {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Av2Error::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn content(path: &Path, problem: impl Into<String>) -> Self {
        Av2Error::Content {
            path: path.to_path_buf(),
            problem: problem.into(),
        }
    }

    pub(crate) fn unwritable(problem: impl Into<String>) -> Self {
        Av2Error::Unwritable {
            problem: problem.into(),
        }
    }
}
