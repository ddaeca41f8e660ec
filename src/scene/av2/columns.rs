//! Typed access to the columns of one parquet record batch, tolerant of the physical variations found
//! in AV2 files (written by pyarrow, fastparquet, polars …): integers of any width and sign, floats of
//! any width, strings as utf8 / large utf8 / views / binary / dictionaries. Every failure names the file,
//! the column and, for a bad cell, the row.

use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::{
    Float16Type, Float32Type, Float64Type, Int16Type, Int32Type, Int64Type, Int8Type, UInt16Type,
    UInt32Type, UInt64Type, UInt8Type,
};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;

use super::Av2Error;

/// The columns of one batch; `first_row` is the batch's first row in the file, for error messages.
pub(super) struct Columns<'a> {
    pub path: &'a Path,
    pub batch: &'a RecordBatch,
    pub first_row: usize,
}

/// Builds the error for a bad cell.
pub(super) fn bad_value(
    path: &Path,
    row: usize,
    column: &'static str,
    problem: impl Into<String>,
) -> Av2Error {
    Av2Error::Value {
        path: path.to_path_buf(),
        row,
        column,
        problem: problem.into(),
    }
}

impl<'a> Columns<'a> {
    fn column(&self, name: &'static str) -> Result<&'a ArrayRef, Av2Error> {
        self.batch
            .column_by_name(name)
            .ok_or_else(|| Av2Error::MissingColumn {
                path: self.path.to_path_buf(),
                column: name,
            })
    }

    fn wrong_type(&self, name: &'static str, found: &DataType, expected: &'static str) -> Av2Error {
        Av2Error::ColumnType {
            path: self.path.to_path_buf(),
            column: name,
            found: found.to_string(),
            expected,
        }
    }

    fn null_check(&self, name: &'static str, array: &dyn Array) -> Result<(), Av2Error> {
        match array.logical_nulls() {
            Some(nulls) if nulls.null_count() > 0 => {
                let i = (0..array.len()).find(|&i| nulls.is_null(i)).unwrap_or(0);
                Err(bad_value(self.path, self.first_row + i, name, "is null"))
            }
            _ => Ok(()),
        }
    }

    /// An integer column as i64. Floats are accepted when they hold whole numbers (pandas turns an
    /// integer column with gaps into floats).
    pub fn ints(&self, name: &'static str) -> Result<Vec<i64>, Av2Error> {
        let array = self.column(name)?;
        self.null_check(name, array.as_ref())?;
        macro_rules! signed {
            ($t:ty) => {
                array
                    .as_primitive::<$t>()
                    .values()
                    .iter()
                    .map(|&v| v as i64)
                    .collect()
            };
        }
        let too_big = |i: usize, v: u64| {
            bad_value(
                self.path,
                self.first_row + i,
                name,
                format!("{v} does not fit an i64"),
            )
        };
        let not_whole = |i: usize, v: f64| {
            bad_value(
                self.path,
                self.first_row + i,
                name,
                format!("{v} is not a whole number"),
            )
        };
        let from_float = |values: &mut dyn Iterator<Item = f64>| -> Result<Vec<i64>, Av2Error> {
            values
                .enumerate()
                .map(|(i, v)| {
                    // `i64::MAX as f64` rounds to 2⁶³, the first float that does not fit.
                    if v.fract() == 0.0 && v.abs() < i64::MAX as f64 {
                        Ok(v as i64)
                    } else {
                        Err(not_whole(i, v))
                    }
                })
                .collect()
        };
        Ok(match array.data_type() {
            DataType::Int8 => signed!(Int8Type),
            DataType::Int16 => signed!(Int16Type),
            DataType::Int32 => signed!(Int32Type),
            DataType::Int64 => signed!(Int64Type),
            DataType::UInt8 => signed!(UInt8Type),
            DataType::UInt16 => signed!(UInt16Type),
            DataType::UInt32 => signed!(UInt32Type),
            DataType::UInt64 => array
                .as_primitive::<UInt64Type>()
                .values()
                .iter()
                .enumerate()
                .map(|(i, &v)| i64::try_from(v).map_err(|_| too_big(i, v)))
                .collect::<Result<_, _>>()?,
            DataType::Float32 => from_float(
                &mut array
                    .as_primitive::<Float32Type>()
                    .values()
                    .iter()
                    .map(|&v| v as f64),
            )?,
            DataType::Float64 => {
                from_float(&mut array.as_primitive::<Float64Type>().values().iter().copied())?
            }
            other => return Err(self.wrong_type(name, other, "an integer")),
        })
    }

    /// A numeric column as f64 (floats of any width, or integers).
    pub fn floats(&self, name: &'static str) -> Result<Vec<f64>, Av2Error> {
        let array = self.column(name)?;
        self.null_check(name, array.as_ref())?;
        macro_rules! convert {
            ($t:ty) => {
                array
                    .as_primitive::<$t>()
                    .values()
                    .iter()
                    .map(|&v| v as f64)
                    .collect()
            };
        }
        Ok(match array.data_type() {
            DataType::Float64 => array.as_primitive::<Float64Type>().values().to_vec(),
            DataType::Float32 => convert!(Float32Type),
            DataType::Float16 => array
                .as_primitive::<Float16Type>()
                .values()
                .iter()
                .map(|v| v.to_f64())
                .collect(),
            DataType::Int8 => convert!(Int8Type),
            DataType::Int16 => convert!(Int16Type),
            DataType::Int32 => convert!(Int32Type),
            DataType::Int64 => convert!(Int64Type),
            DataType::UInt8 => convert!(UInt8Type),
            DataType::UInt16 => convert!(UInt16Type),
            DataType::UInt32 => convert!(UInt32Type),
            DataType::UInt64 => convert!(UInt64Type),
            other => return Err(self.wrong_type(name, other, "a number")),
        })
    }

    /// A string column, in whichever of arrow's string encodings the file uses.
    pub fn strings(&self, name: &'static str) -> Result<Strings<'a>, Av2Error> {
        let array = self.column(name)?;
        self.null_check(name, array.as_ref())?;
        Strings::of(array.as_ref())
            .ok_or_else(|| self.wrong_type(name, array.data_type(), "strings"))
    }
}

/// A string column; `get` borrows from the batch, so reading a row allocates nothing.
pub(super) enum Strings<'a> {
    Utf8(&'a arrow_array::StringArray),
    LargeUtf8(&'a arrow_array::LargeStringArray),
    Utf8View(&'a arrow_array::StringViewArray),
    Binary(&'a arrow_array::BinaryArray),
    LargeBinary(&'a arrow_array::LargeBinaryArray),
    BinaryView(&'a arrow_array::BinaryViewArray),
    Dictionary {
        keys: Vec<usize>,
        values: Box<Strings<'a>>,
    },
}

impl<'a> Strings<'a> {
    fn of(array: &'a dyn Array) -> Option<Self> {
        Some(match array.data_type() {
            DataType::Utf8 => Strings::Utf8(array.as_string::<i32>()),
            DataType::LargeUtf8 => Strings::LargeUtf8(array.as_string::<i64>()),
            DataType::Utf8View => Strings::Utf8View(array.as_string_view()),
            // fastparquet and older writers may store strings without the UTF8 annotation.
            DataType::Binary => Strings::Binary(array.as_binary::<i32>()),
            DataType::LargeBinary => Strings::LargeBinary(array.as_binary::<i64>()),
            DataType::BinaryView => Strings::BinaryView(array.as_binary_view()),
            DataType::Dictionary(_, _) => {
                let dictionary = array.as_any_dictionary_opt()?;
                let values = dictionary.values().as_ref();
                let keys = if values.is_empty() {
                    // Only possible when every key is null, which the null check has refused.
                    vec![0; array.len()]
                } else {
                    dictionary.normalized_keys()
                };
                let values = Box::new(Strings::of(values)?);
                Strings::Dictionary { keys, values }
            }
            _ => return None,
        })
    }

    /// The string at `i`, or why there is none.
    pub fn get(&self, i: usize) -> Result<&'a str, String> {
        let utf8 = |bytes: &'a [u8]| {
            std::str::from_utf8(bytes).map_err(|e| format!("is not valid UTF-8 ({e})"))
        };
        match self {
            Strings::Utf8(a) => Ok(a.value(i)),
            Strings::LargeUtf8(a) => Ok(a.value(i)),
            Strings::Utf8View(a) => Ok(a.value(i)),
            Strings::Binary(a) => utf8(a.value(i)),
            Strings::LargeBinary(a) => utf8(a.value(i)),
            Strings::BinaryView(a) => utf8(a.value(i)),
            Strings::Dictionary { keys, values } => {
                let key = keys[i];
                values.get(key)
            }
        }
    }
}
