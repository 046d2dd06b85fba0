//! A named parameter store: every weight and buffer of a model as a candle [`Var`], keyed by
//! its torchvision-style name, created in a fixed order from one seeded RNG so that a seed
//! determines the initialisation exactly.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use rand::Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Uniform};

use crate::error::{ModelError, Result};

/// How a new parameter is filled.
#[derive(Debug, Clone, Copy)]
pub enum Init {
    /// Every entry equal to this value.
    Const(f32),
    /// Normal with mean 0 and this standard deviation.
    Normal(f32),
    /// Uniform on `[-a, a]`.
    Uniform(f32),
}

/// One stored parameter.
#[derive(Debug, Clone)]
pub struct Param {
    /// The variable (its tensor is what the model reads).
    pub var: Var,
    /// Whether the optimiser updates it (false for batch-norm running statistics).
    pub trainable: bool,
}

/// All parameters of a model, by name.
#[derive(Debug)]
pub struct ParamStore {
    device: Device,
    dtype: DType,
    entries: BTreeMap<String, Param>,
    rng: ChaCha8Rng,
}

impl ParamStore {
    /// An empty store whose initialisations draw from a ChaCha8 RNG seeded with `seed`.
    pub fn new(device: &Device, seed: u64) -> Self {
        Self::with_dtype(device, seed, DType::F32)
    }

    /// [`ParamStore::new`] with parameters of type `dtype`. The initial values are drawn in f32
    /// whatever the type, so an f64 store starts from exactly the weights of an f32 store with
    /// the same seed.
    pub fn with_dtype(device: &Device, seed: u64, dtype: DType) -> Self {
        ParamStore { device: device.clone(), dtype, entries: BTreeMap::new(), rng: ChaCha8Rng::seed_from_u64(seed) }
    }

    /// The parameters' float type.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The device the parameters live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Creates the parameter `name` (panics on a duplicate name: that is a bug in a model
    /// constructor, not bad input) and returns its tensor.
    pub fn create(&mut self, name: &str, shape: &[usize], init: Init, trainable: bool) -> Result<Tensor> {
        assert!(!self.entries.contains_key(name), "parameter {name} created twice");
        let n: usize = shape.iter().product();
        let data: Vec<f32> = match init {
            Init::Const(c) => vec![c; n],
            Init::Normal(std) => {
                let d = Normal::new(0.0f32, std.max(0.0)).map_err(|e| ModelError::Invalid(e.to_string()))?;
                (0..n).map(|_| d.sample(&mut self.rng)).collect()
            }
            Init::Uniform(a) => {
                if a == 0.0 {
                    vec![0.0; n]
                } else {
                    let d = Uniform::new_inclusive(-a, a).map_err(|e| ModelError::Invalid(e.to_string()))?;
                    (0..n).map(|_| d.sample(&mut self.rng)).collect()
                }
            }
        };
        let t = Tensor::from_vec(data, shape, &self.device)?.to_dtype(self.dtype)?;
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        self.entries.insert(name.to_string(), Param { var, trainable });
        Ok(out)
    }

    /// Draws a raw `u64` from the initialisation RNG (for seeds of derived objects).
    pub fn next_seed(&mut self) -> u64 {
        self.rng.random()
    }

    /// The parameter called `name`.
    pub fn get(&self, name: &str) -> Option<&Param> {
        self.entries.get(name)
    }

    /// All parameters in name order.
    pub fn iter(&self) -> impl Iterator<Item = (&String, &Param)> {
        self.entries.iter()
    }

    /// The trainable parameters in name order.
    pub fn trainable(&self) -> Vec<(String, Var)> {
        self.entries.iter().filter(|(_, p)| p.trainable).map(|(n, p)| (n.clone(), p.var.clone())).collect()
    }

    /// Number of trainable scalars.
    pub fn trainable_count(&self) -> usize {
        self.entries.values().filter(|p| p.trainable).map(|p| p.var.elem_count()).sum()
    }

    /// Writes every parameter (and buffer) to a safetensors file, atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        let map: HashMap<String, Tensor> =
            self.entries.iter().map(|(n, p)| (n.clone(), p.var.as_tensor().clone())).collect();
        hyperpose_io::write_atomic_with(path, |tmp| {
            candle_core::safetensors::save(&map, tmp)
                .map_err(|e| ModelError::Safetensors { path: path.to_path_buf(), message: e.to_string() })
        })
    }

    /// Loads every parameter from a safetensors file written by [`ParamStore::save`]: each
    /// name must be present with the same shape and the file may hold nothing else.
    pub fn load_strict(&self, path: &Path) -> Result<()> {
        let tensors = read_safetensors(path, &self.device)?;
        for name in tensors.keys() {
            if !self.entries.contains_key(name) {
                return Err(ModelError::UnexpectedTensor { path: path.to_path_buf(), name: name.clone() });
            }
        }
        self.assign_from(path, &tensors, "")
    }

    /// Sets every parameter whose name starts with `prefix` from `tensors[name − prefix]`,
    /// checking presence and shapes. Used for our checkpoints (empty prefix) and for
    /// torchvision backbones (prefix `backbone.`).
    pub fn assign_from(&self, path: &Path, tensors: &HashMap<String, Tensor>, prefix: &str) -> Result<()> {
        // Check everything first so that a bad file leaves the model untouched.
        let mut plan = Vec::new();
        for (name, p) in self.entries.iter().filter(|(n, _)| n.starts_with(prefix)) {
            let key = &name[prefix.len()..];
            let t = tensors.get(key).ok_or_else(|| ModelError::MissingTensor {
                path: path.to_path_buf(),
                name: key.to_string(),
                found: tensors.len(),
            })?;
            if t.dims() != p.var.dims() {
                return Err(ModelError::ShapeMismatch {
                    path: path.to_path_buf(),
                    name: key.to_string(),
                    expected: p.var.dims().to_vec(),
                    found: t.dims().to_vec(),
                });
            }
            plan.push((p, t));
        }
        for (p, t) in plan {
            let t = t.to_dtype(self.dtype)?.to_device(&self.device)?;
            p.var.set(&t)?;
        }
        Ok(())
    }
}

/// Reads a whole safetensors file, naming the file in errors.
pub fn read_safetensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    let bytes = std::fs::read(path).map_err(|e| ModelError::io(path, e))?;
    candle_core::safetensors::load_buffer(&bytes, device)
        .map_err(|e| ModelError::Safetensors { path: path.to_path_buf(), message: e.to_string() })
}
