//! Reader of PyTorch checkpoints as `torch.save` writes them (PyTorch Lightning's included): a zip
//! archive holding `<root>/data.pkl`, the pickled object, and `<root>/data/<key>`, one file of raw
//! little-endian bytes per tensor storage. The pickle is parsed into an object tree (candle's
//! pickle machine) without running any of it; tensors are rebuilt from their storage, offset, size
//! and stride, with every index checked against the storage.

use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

use anyhow::{bail, Context};
use candle_core::pickle::{Object, Stack};
use candle_core::{DType, Device, Tensor};

/// An opened checkpoint: its pickled object tree and the archive its tensor storages live in.
pub struct Checkpoint {
    /// The file, for error messages.
    file: String,
    /// The archive's root folder (`archive` for torch ≥ 1.6 archives, the file's stem for older ones).
    root: String,
    zip: zip::ZipArchive<std::io::Cursor<Vec<u8>>>,
    object: Object,
}

/// A tensor's storage as its persistent id names it.
struct StorageRef {
    key: String,
    dtype: DType,
    numel: usize,
}

impl Checkpoint {
    /// Opens `path`, parsing its pickle. Anything that is not a torch zip checkpoint is an error
    /// naming the file.
    pub fn open(path: &Path) -> anyhow::Result<Checkpoint> {
        let file = path.display().to_string();
        let bytes = std::fs::read(path).with_context(|| format!("{file}: cannot read"))?;
        Self::from_bytes(bytes, &file)
    }

    /// [`Checkpoint::open`] on bytes already read; `file` names them in errors.
    pub fn from_bytes(bytes: Vec<u8>, file: &str) -> anyhow::Result<Checkpoint> {
        let file = file.to_string();
        let not_torch = || {
            format!(
                "{file}: not a PyTorch checkpoint (torch.save writes a zip archive holding data.pkl; \
                 the file may be truncated, or saved in torch's legacy pre-1.6 format)"
            )
        };
        let mut zip = zip::ZipArchive::new(std::io::Cursor::new(bytes)).with_context(not_torch)?;
        let pickle = zip
            .file_names()
            .filter_map(Result::ok)
            .find(|n| n.ends_with("/data.pkl") || n == "data.pkl")
            .map(|n| n.into_owned())
            .with_context(not_torch)?;
        let root = pickle
            .strip_suffix("data.pkl")
            .unwrap_or_default()
            .trim_end_matches('/')
            .to_string();
        let byteorder = format!("{root}/byteorder");
        if zip.index_for_name(&byteorder).is_some() {
            let order = read_entry(&mut zip, &byteorder, &file)?;
            if order.trim_ascii() != b"little" {
                bail!(
                    "{file}: tensors are stored {}-endian; only little-endian checkpoints are supported",
                    String::from_utf8_lossy(&order).trim()
                );
            }
        }
        let data = read_entry(&mut zip, &pickle, &file)?;
        let mut stack = Stack::empty();
        stack
            .read_loop(&mut std::io::Cursor::new(&data))
            .map_err(|e| anyhow::anyhow!("{file}: {pickle}: unreadable pickle: {e}"))?;
        let object = stack
            .finalize()
            .map_err(|e| anyhow::anyhow!("{file}: {pickle}: unreadable pickle: {e}"))?;
        Ok(Checkpoint {
            file,
            root,
            zip,
            object,
        })
    }

    /// The file, as given.
    pub fn file(&self) -> &str {
        &self.file
    }

    /// The value of a top-level key when the checkpoint is a dict with string keys.
    pub fn get(&self, key: &str) -> Option<&Object> {
        match &self.object {
            Object::Dict(items) => dict_get(items, key),
            _ => None,
        }
    }

    /// The top-level string keys (e.g. `state_dict`, `hyper_parameters`, `optimizer_states`), sorted.
    pub fn keys(&self) -> Vec<String> {
        let mut keys: Vec<String> = match &self.object {
            Object::Dict(items) => items
                .iter()
                .filter_map(|(k, _)| match k {
                    Object::Unicode(s) => Some(s.clone()),
                    _ => None,
                })
                .collect(),
            _ => Vec::new(),
        };
        keys.sort();
        keys
    }

    /// The tensors of the dict under top-level `key` (a state dict), as f32. Every entry must be a
    /// floating-point tensor except torch's `_metadata` (module versions); anything else is an
    /// error naming the entry.
    pub fn tensors(&mut self, key: &str) -> anyhow::Result<HashMap<String, Tensor>> {
        let file = self.file.clone();
        let Some(Object::Dict(items)) = self.get(key).cloned() else {
            bail!("{file}: no `{key}` dict (is this a PyTorch Lightning checkpoint?)");
        };
        let mut storages: HashMap<String, Vec<u8>> = HashMap::new();
        let mut out = HashMap::with_capacity(items.len());
        for (name, value) in items {
            let Object::Unicode(name) = name else {
                bail!("{file}: `{key}` has a key that is not a string: {name:?}");
            };
            if name == "_metadata" {
                continue;
            }
            let tensor = self
                .tensor(&value, &mut storages)
                .with_context(|| format!("{file}: {key}.{name}"))?;
            if out.insert(name.clone(), tensor).is_some() {
                bail!("{file}: `{key}` holds {name} twice");
            }
        }
        Ok(out)
    }

    /// Rebuilds the tensor `value` pickles (`torch._utils._rebuild_tensor_v2`, possibly inside
    /// `_rebuild_parameter` or `_rebuild_from_type_v2`), caching storages already read.
    fn tensor(
        &mut self,
        value: &Object,
        storages: &mut HashMap<String, Vec<u8>>,
    ) -> anyhow::Result<Tensor> {
        let (callable, args) = reduce_of(value).context("not a tensor")?;
        let (module, class) = class_of(callable).context("not a tensor")?;
        let args = tuple_of(args).context("malformed tensor arguments")?;
        match (module, class) {
            ("torch._utils", "_rebuild_tensor_v2") => {}
            ("torch._utils", "_rebuild_parameter") | ("torch._tensor", "_rebuild_from_type_v2") => {
                // (_rebuild_tensor_v2(...), requires_grad, hooks) / (func, type, (args), state)
                let inner = match class {
                    "_rebuild_parameter" => args.first(),
                    _ => None,
                };
                if let Some(inner) = inner {
                    return self.tensor(inner, storages);
                }
                let (func, inner_args) = (args.first(), args.get(2));
                match (func, inner_args) {
                    (Some(f), Some(a)) => {
                        let rebuilt = Object::Reduce {
                            callable: Box::new(f.clone()),
                            args: Box::new(a.clone()),
                        };
                        return self.tensor(&rebuilt, storages);
                    }
                    _ => bail!("malformed {module}.{class} arguments"),
                }
            }
            _ => bail!("not a tensor but a {module}.{class} object"),
        }
        // (storage, storage_offset, size, stride, requires_grad, backward_hooks[, metadata])
        if args.len() < 4 {
            bail!(
                "malformed tensor: {} arguments to _rebuild_tensor_v2",
                args.len()
            );
        }
        let storage = storage_ref(&args[0])?;
        let offset = non_negative(&args[1]).context("storage offset")?;
        let size = usizes(&args[2]).context("size")?;
        let stride = usizes(&args[3]).context("stride")?;
        if size.len() != stride.len() {
            bail!("size {size:?} and stride {stride:?} differ in rank");
        }
        let bytes = match storages.get(&storage.key) {
            Some(b) => b,
            None => {
                let entry = format!("{}/data/{}", self.root, storage.key);
                let b = read_entry(&mut self.zip, &entry, &self.file)?;
                storages.entry(storage.key.clone()).or_insert(b)
            }
        };
        let es = storage.dtype.size_in_bytes();
        if bytes.len() < storage.numel.saturating_mul(es) {
            bail!(
                "storage {} holds {} bytes, fewer than its {} elements",
                storage.key,
                bytes.len(),
                storage.numel
            );
        }
        let data = gather(bytes, es, storage.numel, offset, &size, &stride)
            .with_context(|| format!("storage {}", storage.key))?;
        let t = Tensor::from_raw_buffer(&data, storage.dtype, &size, &Device::Cpu)?;
        Ok(t.to_dtype(DType::F32)?)
    }
}

fn read_entry(
    zip: &mut zip::ZipArchive<std::io::Cursor<Vec<u8>>>,
    name: &str,
    file: &str,
) -> anyhow::Result<Vec<u8>> {
    let mut entry = zip
        .by_name(name)
        .with_context(|| format!("{file}: archive entry {name} missing or unreadable"))?;
    let mut out = Vec::with_capacity(usize::try_from(entry.size()).unwrap_or(0).min(1 << 30));
    entry
        .read_to_end(&mut out)
        .with_context(|| format!("{file}: archive entry {name} is damaged"))?;
    Ok(out)
}

/// The bytes of the strided view (`offset`, `size`, `stride` in elements of `es` bytes) of a storage
/// of `numel` elements, row-major; every index is checked against the storage.
fn gather(
    bytes: &[u8],
    es: usize,
    numel: usize,
    offset: usize,
    size: &[usize],
    stride: &[usize],
) -> anyhow::Result<Vec<u8>> {
    let count = size
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .context("size overflows")?;
    if count == 0 {
        return Ok(Vec::new());
    }
    let last = size
        .iter()
        .zip(stride)
        .try_fold(offset, |a, (&d, &s)| a.checked_add((d - 1).checked_mul(s)?))
        .context("strides overflow")?;
    if last >= numel {
        bail!("the view (offset {offset}, size {size:?}, stride {stride:?}) reaches past the storage's {numel} elements");
    }
    let mut out = Vec::with_capacity(count * es);
    let mut index = vec![0usize; size.len()];
    for _ in 0..count {
        let at = offset + index.iter().zip(stride).map(|(i, s)| i * s).sum::<usize>();
        out.extend_from_slice(&bytes[at * es..(at + 1) * es]);
        for d in (0..size.len()).rev() {
            index[d] += 1;
            if index[d] < size[d] {
                break;
            }
            index[d] = 0;
        }
    }
    Ok(out)
}

/// `("storage", torch.<Type>Storage, key, location, numel)` under BINPERSID.
fn storage_ref(obj: &Object) -> anyhow::Result<StorageRef> {
    let Object::PersistentLoad(id) = obj else {
        bail!("tensor storage is not a persistent reference");
    };
    let id = tuple_of(id).context("malformed storage reference")?;
    let (Some(Object::Unicode(kind)), Some(class), Some(Object::Unicode(key)), Some(numel)) =
        (id.first(), id.get(1), id.get(2), id.get(4))
    else {
        bail!("malformed storage reference {id:?}");
    };
    if kind != "storage" {
        bail!("unknown persistent reference kind {kind:?}");
    }
    let (_, class) = class_of(class).context("malformed storage type")?;
    let dtype = match class {
        "FloatStorage" => DType::F32,
        "DoubleStorage" => DType::F64,
        "HalfStorage" => DType::F16,
        "BFloat16Storage" => DType::BF16,
        other => bail!("{other} tensors are not supported (floating-point weights only)"),
    };
    if key.contains('/') || key.contains("..") {
        bail!("storage key {key:?} is not a plain name");
    }
    Ok(StorageRef {
        key: key.clone(),
        dtype,
        numel: non_negative(numel).context("storage size")?,
    })
}

/// The value under string `key` of a pickled dict's items.
pub fn dict_get<'a>(items: &'a [(Object, Object)], key: &str) -> Option<&'a Object> {
    items.iter().find_map(|(k, v)| match k {
        Object::Unicode(s) if s == key => Some(v),
        _ => None,
    })
}

fn reduce_of(obj: &Object) -> Option<(&Object, &Object)> {
    match obj {
        Object::Reduce { callable, args } => Some((callable, args)),
        _ => None,
    }
}

fn class_of(obj: &Object) -> Option<(&str, &str)> {
    match obj {
        Object::Class {
            module_name,
            class_name,
        } => Some((module_name, class_name)),
        _ => None,
    }
}

fn tuple_of(obj: &Object) -> Option<&[Object]> {
    match obj {
        Object::Tuple(v) => Some(v),
        _ => None,
    }
}

fn non_negative(obj: &Object) -> anyhow::Result<usize> {
    match obj {
        Object::Int(i) if *i >= 0 => Ok(*i as usize),
        Object::Long(i) if *i >= 0 => Ok(usize::try_from(*i)?),
        other => bail!("expected a non-negative integer, got {other:?}"),
    }
}

fn usizes(obj: &Object) -> anyhow::Result<Vec<usize>> {
    tuple_of(obj)
        .with_context(|| format!("expected a tuple, got {obj:?}"))?
        .iter()
        .map(non_negative)
        .collect()
}

/// A pickled value as JSON: numbers, strings, booleans, None, lists, tuples and string-keyed dicts
/// as themselves; any other object as a string naming its type.
pub fn to_json(obj: &Object) -> serde_json::Value {
    use serde_json::Value;
    match obj {
        Object::Int(i) => Value::from(*i),
        Object::Long(i) => Value::from(*i),
        Object::Float(f) => serde_json::Number::from_f64(*f)
            .map(Value::Number)
            .unwrap_or_else(|| Value::String(f.to_string())),
        Object::Unicode(s) => Value::String(s.clone()),
        Object::Bool(b) => Value::Bool(*b),
        Object::None => Value::Null,
        Object::Tuple(v) | Object::List(v) => Value::Array(v.iter().map(to_json).collect()),
        Object::Dict(items) if items.iter().all(|(k, _)| matches!(k, Object::Unicode(_))) => {
            Value::Object(
                items
                    .iter()
                    .filter_map(|(k, v)| match k {
                        Object::Unicode(k) => Some((k.clone(), to_json(v))),
                        _ => None,
                    })
                    .collect(),
            )
        }
        Object::Reduce { callable, .. } | Object::Build { callable, .. } => {
            match class_of(callable) {
                Some((m, c)) => Value::String(format!("<{m}.{c} object>")),
                None => Value::String("<python object>".into()),
            }
        }
        other => Value::String(format!("<{}>", short_kind(other))),
    }
}

fn short_kind(obj: &Object) -> &'static str {
    match obj {
        Object::Class { .. } => "python class",
        Object::Dict(_) => "dict with non-string keys",
        Object::PersistentLoad(_) => "storage reference",
        _ => "python object",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gather_reads_strided_views_and_refuses_out_of_range() {
        let storage: Vec<u8> = (0u8..12).collect();
        // A transposed 2 × 3 view of a 3 × 2 row-major storage of 1-byte elements.
        let t = gather(&storage, 1, 6, 0, &[2, 3], &[1, 2]).unwrap();
        assert_eq!(t, vec![0, 2, 4, 1, 3, 5]);
        let off = gather(&storage, 2, 6, 1, &[2], &[2]).unwrap();
        assert_eq!(off, vec![2, 3, 6, 7]);
        assert!(gather(&storage, 1, 6, 4, &[3], &[1]).is_err());
        assert!(gather(&storage, 1, 6, 0, &[2, usize::MAX], &[1, 2]).is_err());
        assert!(gather(&storage, 1, 6, 0, &[0, 7], &[1, 2])
            .unwrap()
            .is_empty());
    }

    #[test]
    fn not_a_zip_is_an_error_naming_the_file() {
        let e = Checkpoint::from_bytes(b"\x80\x02}q\x00.".to_vec(), "x.ckpt")
            .err()
            .unwrap()
            .to_string();
        assert!(e.starts_with("x.ckpt: not a PyTorch checkpoint"), "{e}");
    }
}
