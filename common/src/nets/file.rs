//! Network files: safetensors (loadable from PyTorch) with metadata naming what the network is, the env
//! and its dimensions, so that a model of another env or shape is an error on load, not garbage.
//! Written atomically (temporary file, then rename).

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::error::NetError;

/// Tensors (name, shape, values) and string metadata.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TensorFile {
    pub tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
    pub metadata: HashMap<String, String>,
}

impl TensorFile {
    pub fn tensor(&self, name: &str) -> Option<(&[usize], &[f32])> {
        self.tensors
            .iter()
            .find(|(n, _, _)| n == name)
            .map(|(_, s, v)| (s.as_slice(), v.as_slice()))
    }

    /// The metadata entry `key`, or an error naming the file and the key.
    pub fn require(&self, path: &Path, key: &str) -> Result<&str, NetError> {
        self.metadata
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| NetError::Metadata {
                path: path.to_path_buf(),
                reason: format!("missing metadata entry '{key}'"),
            })
    }

    pub fn save(&self, path: &Path) -> Result<(), NetError> {
        let write_err = |reason: String| NetError::Write {
            path: path.to_path_buf(),
            reason,
        };
        let bytes: Vec<Vec<u8>> = self
            .tensors
            .iter()
            .map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect())
            .collect();
        let views = self
            .tensors
            .iter()
            .zip(&bytes)
            .map(|((name, shape, _), b)| {
                TensorView::new(Dtype::F32, shape.clone(), b)
                    .map(|v| (name.clone(), v))
                    .map_err(|e| write_err(format!("{e:?}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let meta = Some(self.metadata.clone());
        let serialized = safetensors::tensor::serialize(views, &meta)
            .map_err(|e| write_err(format!("{e:?}")))?;
        crate::fsutil::write_atomic(path, &serialized).map_err(|e| write_err(e.to_string()))
    }

    pub fn load(path: &Path) -> Result<Self, NetError> {
        let bad = |reason: String| NetError::Corrupt {
            path: path.to_path_buf(),
            reason,
        };
        let bytes = std::fs::read(path).map_err(|e| NetError::Read {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|e| bad(format!("not a safetensors file ({e:?})")))?;
        let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| bad(format!("{e:?}")))?;
        let mut tensors = vec![];
        let mut names: Vec<String> = st.names().into_iter().cloned().collect();
        names.sort();
        for name in names {
            let view = st
                .tensor(&name)
                .map_err(|e| bad(format!("{name}: {e:?}")))?;
            if view.dtype() != Dtype::F32 {
                return Err(bad(format!(
                    "tensor '{name}' is {:?}, expected F32",
                    view.dtype()
                )));
            }
            let values: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            if let Some(i) = values.iter().position(|x| !x.is_finite()) {
                return Err(bad(format!("tensor '{name}' element {i} is {}", values[i])));
            }
            tensors.push((name, view.shape().to_vec(), values));
        }
        Ok(TensorFile {
            tensors,
            metadata: meta.metadata().clone().unwrap_or_default(),
        })
    }
}
