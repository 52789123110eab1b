//! The model file: everything inference needs, in `safetensors` with JSON metadata, so numpy
//! (`safetensors.numpy.load_file`) and ReservoirPy users can read it too.
//!
//! Tensors (little-endian f32 unless noted): `w_res` [n, n] (f32, or int8 with the f32 factor
//! `w_res.scale` [1]: W_res = scale · w_res; or, for a sparse reservoir, `w_res.row_ptr` u32
//! [n+1], `w_res.cols` u32 [nnz], `w_res.values` [nnz] (f32, or int8 with `w_res.scale`)),
//! `w_in` [n, n_i],
//! `bias` [n], `leak` [n], `w_out` [classes, n+1] (bias last), `input_mean` and `input_std`
//! [n_i] (inputs are normalised as (u − mean) / std before the reservoir).
//! An int8 `w_res` is multiplied by the state in 14-bit fixed point, summed exactly in integers
//! ([`crate::int8`]). Version 1 files multiplied by the f32 state and are refused; version 2
//! files are refused ([`READS`]). A bfloat16 `w_res` (versions 2 and 3 could hold one) is
//! refused: bfloat16 storage was retired (the best choice in no case measured, see the README),
//! and reading it as f32 would predict other bits than it was trained to.
//! Metadata: `format` = "echoloc-model", `version` = "5", `task`, `d_t`, `robot` (the robot
//! description's JSON, see `echoloc_schemas::robot`: the model takes that robot's frames and
//! refuses any other's), `class_names` and `input_names` (JSON arrays; the input names are the
//! robot's value names), `allow_none`, provenance (`reservoir`, `lambda`, `training`, …; a
//! `reservoir` that is not the tensors' reservoir is refused), and
//! `checksum`: the CRC-32 of every tensor (name, dtype, shape, bytes) and every other metadata
//! entry, in name order, as 8 hex digits. A file changed after it was written (a flipped bit in a
//! weight would otherwise load as a model that predicts something else) is refused. Version 4
//! added the checksum, version 5 the robot; older files are refused (see [`READS`]).
//! Version 6 is version 5 with band-pass neurons: a `band` tensor [n], each neuron's second
//! low-pass rate ([`crate::esn`]). It is written only for a reservoir that has them, so a build
//! that reads only version 5 refuses such a model instead of running it without its second stage;
//! every other model is still written as version 5.

use crate::esn::{Reservoir, State, Weights};
use crate::readout::{winner, Readout};
use crate::ReservoirError;
use echoloc_schemas::{Robot, Task};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The `format` metadata value of every model file.
pub const FORMAT: &str = "echoloc-model";
/// The model file version this code writes for a reservoir without band-pass neurons.
pub const VERSION: &str = "5";
/// The version written for a reservoir with band-pass neurons (a `band` tensor).
pub const VERSION_BAND_PASS: &str = "6";
/// The versions this code reads. Version 5 added the robot description; versions 2 to 4 (all
/// e-puck models, without the sensors' range) are refused with a request to train again: which
/// sensor range they were trained at, which a stream must match, is not in them.
pub const READS: [&str; 2] = ["5", "6"];

/// The `checksum` of a model file's tensors and metadata (see the module docs).
fn checksum<'a>(
    tensors: impl Iterator<Item = (&'a str, Dtype, &'a [usize], &'a [u8])>,
    meta: &HashMap<String, String>,
) -> String {
    let mut h = crc32fast::Hasher::new();
    let mut tensors: Vec<_> = tensors.collect();
    tensors.sort_by_key(|t| t.0);
    for (name, dtype, shape, data) in tensors {
        h.update(name.as_bytes());
        h.update(format!("{dtype:?}{shape:?}").as_bytes());
        h.update(&(data.len() as u64).to_le_bytes());
        h.update(data);
    }
    let mut keys: Vec<&String> = meta.keys().filter(|k| *k != "checksum").collect();
    keys.sort();
    for k in keys {
        for part in [k, &meta[k]] {
            h.update(&(part.len() as u64).to_le_bytes());
            h.update(part.as_bytes());
        }
    }
    format!("{:08x}", h.finalize())
}
/// Errors of reading a model file; each names it.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// Cannot read or write the file.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// Not a safetensors file, or damaged / truncated.
    #[error("{}: not a readable safetensors model file ({message})", path.display())]
    Damaged {
        /// The file.
        path: PathBuf,
        /// What the parser said.
        message: String,
    },
    /// A safetensors file, but not an echoloc model this code can use.
    #[error("{}: {message}", path.display())]
    Incompatible {
        /// The file.
        path: PathBuf,
        /// What is missing or wrong.
        message: String,
    },
}

/// Input normalisation: u' = (u − mean) / std per input, fitted on training data.
#[derive(Debug, Clone, PartialEq)]
pub struct Normalizer {
    /// Mean per input, physical units.
    pub mean: Vec<f32>,
    /// Standard deviation per input, physical units (never 0: a constant input gets 1).
    pub std: Vec<f32>,
}

impl Normalizer {
    /// Fits mean and std on input rows.
    pub fn fit(rows: &[Vec<f32>]) -> Normalizer {
        let d = rows.first().map_or(0, |r| r.len());
        let n = rows.len().max(1) as f64;
        let mut mean = vec![0.0f64; d];
        for r in rows {
            for (m, v) in mean.iter_mut().zip(r) {
                *m += *v as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut var = vec![0.0f64; d];
        for r in rows {
            for ((s, v), m) in var.iter_mut().zip(r).zip(&mean) {
                *s += (*v as f64 - m).powi(2);
            }
        }
        Normalizer {
            mean: mean.iter().map(|m| *m as f32).collect(),
            std: var
                .iter()
                .map(|s| {
                    let sd = (s / n).sqrt() as f32;
                    if sd > 1e-12 {
                        sd
                    } else {
                        1.0
                    }
                })
                .collect(),
        }
    }

    /// Normalises `u` into `out`.
    pub fn apply(&self, u: &[f32], out: &mut [f32]) {
        for (((o, v), m), s) in out.iter_mut().zip(u).zip(&self.mean).zip(&self.std) {
            *o = (v - m) / s;
        }
    }
}

/// A trained model: reservoir, readout, normalisation, downsampling factor and labels.
#[derive(Debug, Clone, PartialEq)]
pub struct Model {
    /// The task.
    pub task: Task,
    /// Raw frames per reservoir step.
    pub d_t: u32,
    /// Class names, in output order.
    pub class_names: Vec<String>,
    /// Whether winner-take-all may answer "none" (events).
    pub allow_none: bool,
    /// The reservoir.
    pub reservoir: Reservoir,
    /// The readout.
    pub readout: Readout,
    /// Input normalisation.
    pub normalizer: Normalizer,
    /// The robot whose frames it takes (its inputs are that robot's values, in wire order).
    pub robot: Robot,
    /// Provenance written to and read from the metadata (reservoir config, λ, training data).
    pub provenance: HashMap<String, String>,
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}
fn u32_bytes(v: &[u32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The `w_res.row_ptr` and `w_res.cols` tensors of a sparse W_res (name, dtype, shape, bytes).
fn structure(row_ptr: &[u32], cols: &[u32]) -> [(String, Dtype, Vec<usize>, Vec<u8>); 2] {
    [
        (
            "w_res.row_ptr".into(),
            Dtype::U32,
            vec![row_ptr.len()],
            u32_bytes(row_ptr),
        ),
        (
            "w_res.cols".into(),
            Dtype::U32,
            vec![cols.len()],
            u32_bytes(cols),
        ),
    ]
}

impl Model {
    /// Checks that the parts fit together.
    pub fn validate(&self) -> Result<(), ReservoirError> {
        let (n, n_in) = (self.reservoir.neurons(), self.reservoir.inputs());
        let shape = |what: &str, got: usize, want: usize| {
            if got == want {
                Ok(())
            } else {
                Err(ReservoirError::Shape {
                    what: what.into(),
                    got,
                    want,
                })
            }
        };
        shape("readout neurons", self.readout.neurons(), n)?;
        shape(
            "class names",
            self.class_names.len(),
            self.readout.classes(),
        )?;
        shape(
            &format!("inputs (robot {}'s values)", self.robot.name),
            n_in,
            self.robot.num_values(),
        )?;
        shape("input mean", self.normalizer.mean.len(), n_in)?;
        shape("input std", self.normalizer.std.len(), n_in)?;
        if self.d_t == 0 {
            return Err(ReservoirError::Config {
                field: "d_t".into(),
                message: "0: expected at least 1".into(),
            });
        }
        if self.readout.classes() > echoloc_schemas::MAX_CLASSES {
            return shape(
                "classes",
                self.readout.classes(),
                echoloc_schemas::MAX_CLASSES,
            );
        }
        self.check_provenance()
    }

    /// Checks that the provenance's `reservoir` (what the model says it was trained with)
    /// describes the reservoir its tensors hold: neurons, inputs, each neuron's leak rate and
    /// band-pass rate (as stored, in f32). A file whose description is not its reservoir
    /// (edited, or put together from two models) would be reported, and reproduced, as another
    /// model than it is. Only those fields are read: a setting this build does not know is no
    /// reason to refuse the file.
    fn check_provenance(&self) -> Result<(), ReservoirError> {
        #[derive(serde::Deserialize)]
        struct Said {
            neurons: usize,
            inputs: usize,
            leak_rates: Vec<f64>,
            #[serde(default)]
            band_rates: Vec<f64>,
        }
        let Some(json) = self.provenance.get("reservoir") else {
            return Ok(());
        };
        let bad = |message: String| ReservoirError::Config {
            field: "provenance.reservoir".into(),
            message,
        };
        let said: Said = serde_json::from_str(json)
            .map_err(|e| bad(format!("not a reservoir's settings ({e})")))?;
        let (n, n_in) = (self.reservoir.neurons(), self.reservoir.inputs());
        if said.neurons != n || said.inputs != n_in {
            return Err(bad(format!(
                "says {} neurons and {} inputs; the tensors have {n} and {n_in}",
                said.neurons, said.inputs
            )));
        }
        let pools = said.leak_rates.len();
        if pools == 0
            || pools > n
            || !(said.band_rates.is_empty() || said.band_rates.len() == pools)
        {
            return Err(bad(format!(
                "{pools} leak-rate pools and {} band-pass rates for {n} neurons",
                said.band_rates.len()
            )));
        }
        let per_neuron = |rates: &[f64], tensor: &[f32], name: &str| {
            let said = crate::esn::pool_leak_rates(n, rates);
            match (0..n).find(|&i| said[i] != tensor.get(i).copied().unwrap_or(0.0)) {
                Some(i) => Err(bad(format!(
                    "says neuron {i}'s {name} rate is {}; the tensors have {}",
                    said[i],
                    tensor.get(i).copied().unwrap_or(0.0)
                ))),
                None => Ok(()),
            }
        };
        per_neuron(&said.leak_rates, self.reservoir.leak_rates(), "leak")?;
        let band = if said.band_rates.is_empty() {
            vec![0.0; pools]
        } else {
            said.band_rates
        };
        per_neuron(&band, self.reservoir.band_rates(), "band-pass")
    }

    /// Checks that this model's classes are `classes`, the names world `world` gives its task
    /// (a model whose metadata says `rooms` but whose readout has the 30 classes of the
    /// locations would otherwise answer winners no room has).
    pub fn check_classes(&self, world: &str, classes: &[String]) -> Result<(), ReservoirError> {
        if self.class_names == classes {
            return Ok(());
        }
        let show = |v: &[String]| {
            let head: Vec<&str> = v.iter().take(6).map(|s| s.as_str()).collect();
            let more = if v.len() > 6 { ", …" } else { "" };
            format!(
                "{} {} ({}{more})",
                v.len(),
                self.task.name(),
                head.join(", ")
            )
        };
        Err(ReservoirError::Config {
            field: "class_names".into(),
            message: format!(
                "the model's task is {} with classes {}, but world '{world}' has {}: a model of another task or world, or a file edited by hand",
                self.task.name(),
                show(&self.class_names),
                show(classes),
            ),
        })
    }

    /// Writes the model; the file appears only once complete (written aside, then renamed).
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        self.save_with(path, Vec::new())
    }

    /// [`Model::save`] with more tensors (name, dtype, shape, little-endian bytes), under the
    /// same checksum: an online learner's state in its snapshot. [`Model::load`] reads the
    /// model and checks them with the rest; [`extra_tensor`] reads one back.
    pub fn save_with(
        &self,
        path: &Path,
        extra: Vec<(String, Dtype, Vec<usize>, Vec<u8>)>,
    ) -> Result<(), ModelError> {
        let io = |source| ModelError::Io {
            path: path.to_path_buf(),
            source,
        };
        let (n, n_in, c) = (
            self.reservoir.neurons(),
            self.reservoir.inputs(),
            self.readout.classes(),
        );
        let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = vec![
            (
                "w_in".into(),
                Dtype::F32,
                vec![n, n_in],
                f32_bytes(self.reservoir.input_weights()),
            ),
            (
                "bias".into(),
                Dtype::F32,
                vec![n],
                f32_bytes(self.reservoir.bias()),
            ),
            (
                "leak".into(),
                Dtype::F32,
                vec![n],
                f32_bytes(self.reservoir.leak_rates()),
            ),
            (
                "w_out".into(),
                Dtype::F32,
                vec![c, n + 1],
                f32_bytes(self.readout.weights()),
            ),
            (
                "input_mean".into(),
                Dtype::F32,
                vec![n_in],
                f32_bytes(&self.normalizer.mean),
            ),
            (
                "input_std".into(),
                Dtype::F32,
                vec![n_in],
                f32_bytes(&self.normalizer.std),
            ),
        ];
        // W_res: its values (whole matrix, or the non-zeros after the sparse structure) and,
        // for int8, the common factor.
        let i8_bytes = |v: &[i8]| v.iter().map(|x| *x as u8).collect::<Vec<u8>>();
        let (structure_of, dtype, bytes, count, scale) = match self.reservoir.weights() {
            Weights::Dense(w) => (None, Dtype::F32, f32_bytes(w), w.len(), None),
            Weights::DenseInt8 { values, scale } => (
                None,
                Dtype::I8,
                i8_bytes(values),
                values.len(),
                Some(*scale),
            ),
            Weights::Sparse {
                row_ptr,
                cols,
                values,
            } => (
                Some((row_ptr, cols)),
                Dtype::F32,
                f32_bytes(values),
                values.len(),
                None,
            ),
            Weights::SparseInt8 {
                row_ptr,
                cols,
                values,
                scale,
            } => (
                Some((row_ptr, cols)),
                Dtype::I8,
                i8_bytes(values),
                values.len(),
                Some(*scale),
            ),
        };
        match structure_of {
            None => owned.push(("w_res".into(), dtype, vec![n, n], bytes)),
            Some((row_ptr, cols)) => {
                owned.extend(structure(row_ptr, cols));
                owned.push(("w_res.values".into(), dtype, vec![count], bytes));
            }
        }
        if let Some(scale) = scale {
            owned.push((
                "w_res.scale".into(),
                Dtype::F32,
                vec![1],
                f32_bytes(&[scale]),
            ));
        }
        let band = self.reservoir.band_rates();
        if !band.is_empty() {
            owned.push(("band".into(), Dtype::F32, vec![n], f32_bytes(band)));
        }
        owned.extend(extra);
        let mut views = Vec::new();
        for (name, dtype, shape, bytes) in &owned {
            let v =
                TensorView::new(*dtype, shape.clone(), bytes).map_err(|e| ModelError::Damaged {
                    path: path.to_path_buf(),
                    message: format!("{name}: {e}"),
                })?;
            views.push((name.clone(), v));
        }
        let mut meta = self.provenance.clone();
        meta.insert("format".into(), FORMAT.into());
        meta.insert(
            "version".into(),
            if band.is_empty() {
                VERSION
            } else {
                VERSION_BAND_PASS
            }
            .into(),
        );
        meta.insert("task".into(), self.task.name().into());
        meta.insert("d_t".into(), self.d_t.to_string());
        meta.insert("allow_none".into(), self.allow_none.to_string());
        meta.insert(
            "class_names".into(),
            serde_json::to_string(&self.class_names).unwrap(),
        );
        meta.insert(
            "input_names".into(),
            serde_json::to_string(&self.robot.value_names()).unwrap(),
        );
        meta.insert("robot".into(), self.robot.to_json());
        meta.remove("checksum");
        let sum = checksum(
            views
                .iter()
                .map(|(n, v)| (n.as_str(), v.dtype(), v.shape(), v.data())),
            &meta,
        );
        meta.insert("checksum".into(), sum);
        let bytes = safetensors::serialize(views, Some(meta)).map_err(|e| ModelError::Damaged {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let tmp = path.with_extension("safetensors.partial");
        std::fs::write(&tmp, bytes).map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    }

    /// Reads and checks a model file: a damaged, truncated or incompatible file is an error.
    pub fn load(path: &Path) -> Result<Model, ModelError> {
        let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let damaged = |message: String| ModelError::Damaged {
            path: path.to_path_buf(),
            message,
        };
        let incompatible = |message: String| ModelError::Incompatible {
            path: path.to_path_buf(),
            message,
        };
        let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| damaged(e.to_string()))?;
        let st = SafeTensors::deserialize(&bytes).map_err(|e| damaged(e.to_string()))?;
        let meta = header.metadata().clone().unwrap_or_default();
        let get = |k: &str| {
            meta.get(k)
                .cloned()
                .ok_or_else(|| incompatible(format!("metadata has no '{k}'")))
        };
        // The checksum, if there is one, first: a damaged file is damaged, whatever its
        // (damaged) fields say.
        if let Some(want) = meta.get("checksum") {
            let got = checksum(
                st.tensors()
                    .iter()
                    .map(|(n, v)| (n.as_str(), v.dtype(), v.shape(), v.data())),
                &meta,
            );
            if &got != want {
                return Err(damaged(format!(
                    "checksum {got} is not the {want} it was written with: the file was \
                     changed or damaged after it was written"
                )));
            }
        }
        if get("format")? != FORMAT {
            return Err(incompatible(format!(
                "format is '{}', expected '{FORMAT}'",
                get("format")?
            )));
        }
        let version = get("version")?;
        if !READS.contains(&version.as_str()) {
            let older = version.parse::<u32>().is_ok_and(|v| v < 5);
            return Err(incompatible(format!(
                "model file version {version}; this build reads version {}{}",
                READS.join(", "),
                if older {
                    " (older files do not say which robot and sensor range they were trained \
                     for, which a stream must match): train it again (`trainer train`)"
                } else {
                    ""
                }
            )));
        }
        if !meta.contains_key("checksum") {
            return Err(damaged("metadata has no 'checksum'".into()));
        }
        let task: Task = get("task")?.parse().map_err(incompatible)?;
        let d_t: u32 = get("d_t")?
            .parse()
            .map_err(|_| incompatible(format!("d_t '{}' is not a number", get("d_t").unwrap())))?;
        let allow_none: bool = get("allow_none")?
            .parse()
            .map_err(|_| incompatible("allow_none is not true/false".into()))?;
        let class_names: Vec<String> = serde_json::from_str(&get("class_names")?)
            .map_err(|e| incompatible(format!("class_names: {e}")))?;
        let input_names: Vec<String> = serde_json::from_str(&get("input_names")?)
            .map_err(|e| incompatible(format!("input_names: {e}")))?;
        let robot = Robot::from_json(&get("robot")?, &format!("{} (robot)", path.display()))
            .map_err(|e| incompatible(e.to_string()))?;
        if input_names != robot.value_names() {
            return Err(incompatible(format!(
                "input_names {input_names:?} are not robot {}'s values {:?}",
                robot.name,
                robot.value_names()
            )));
        }

        let tensor =
            |name: &str, dtype: Dtype, shape: Option<&[usize]>| -> Result<Vec<u8>, ModelError> {
                let t = st
                    .tensor(name)
                    .map_err(|_| incompatible(format!("no tensor '{name}'")))?;
                if t.dtype() != dtype {
                    return Err(incompatible(format!(
                        "tensor '{name}' is {:?}, expected {dtype:?}",
                        t.dtype()
                    )));
                }
                if let Some(s) = shape {
                    if t.shape() != s {
                        return Err(incompatible(format!(
                            "tensor '{name}' has shape {:?}, expected {s:?}",
                            t.shape()
                        )));
                    }
                }
                Ok(t.data().to_vec())
            };
        let f32s = |b: Vec<u8>| -> Vec<f32> {
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect()
        };
        let u32s = |b: Vec<u8>| -> Vec<u32> {
            b.chunks_exact(4)
                .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
                .collect()
        };
        let leak = f32s(tensor("leak", Dtype::F32, None)?);
        let n = leak.len();
        let n_in = robot.num_values();
        let c = class_names.len();
        let w_in = f32s(tensor("w_in", Dtype::F32, Some(&[n, n_in]))?);
        let bias = f32s(tensor("bias", Dtype::F32, Some(&[n]))?);
        let w_out = f32s(tensor("w_out", Dtype::F32, Some(&[c, n + 1]))?);
        let mean = f32s(tensor("input_mean", Dtype::F32, Some(&[n_in]))?);
        let std = f32s(tensor("input_std", Dtype::F32, Some(&[n_in]))?);
        let dense = st.tensor("w_res").ok().map(|t| t.dtype());
        let sparse = st.tensor("w_res.values").ok().map(|t| t.dtype());
        if dense == Some(Dtype::BF16) || sparse == Some(Dtype::BF16) {
            return Err(incompatible(
                "W_res is stored as bfloat16, which echoloc no longer runs (int8 is faster and as \
                 accurate); train the model again (`trainer train`, int8 by default)"
                    .into(),
            ));
        }
        let w = if dense == Some(Dtype::I8) {
            let b = tensor("w_res", Dtype::I8, Some(&[n, n]))?;
            let scale = f32s(tensor("w_res.scale", Dtype::F32, Some(&[1]))?)[0];
            Weights::DenseInt8 {
                values: b.iter().map(|v| *v as i8).collect(),
                scale,
            }
        } else if dense.is_some() {
            Weights::Dense(f32s(tensor("w_res", Dtype::F32, Some(&[n, n]))?))
        } else if sparse == Some(Dtype::I8) {
            Weights::SparseInt8 {
                row_ptr: u32s(tensor("w_res.row_ptr", Dtype::U32, Some(&[n + 1]))?),
                cols: u32s(tensor("w_res.cols", Dtype::U32, None)?),
                values: tensor("w_res.values", Dtype::I8, None)?
                    .iter()
                    .map(|v| *v as i8)
                    .collect(),
                scale: f32s(tensor("w_res.scale", Dtype::F32, Some(&[1]))?)[0],
            }
        } else {
            Weights::Sparse {
                row_ptr: u32s(tensor("w_res.row_ptr", Dtype::U32, Some(&[n + 1]))?),
                cols: u32s(tensor("w_res.cols", Dtype::U32, None)?),
                values: f32s(tensor("w_res.values", Dtype::F32, None)?),
            }
        };
        let all_finite = [&w_in, &bias, &w_out, &mean, &std, &leak]
            .iter()
            .all(|v| v.iter().all(|x| x.is_finite()));
        if !all_finite || std.iter().any(|s| *s <= 0.0) {
            return Err(incompatible(
                "non-finite weights or a non-positive input std".into(),
            ));
        }
        let band = match (version.as_str(), st.tensor("band").is_ok()) {
            (VERSION_BAND_PASS, _) => f32s(tensor("band", Dtype::F32, Some(&[n]))?),
            (_, false) => Vec::new(),
            (v, true) => {
                return Err(incompatible(format!(
                    "a 'band' tensor in a version {v} file: band-pass neurons are version \
                     {VERSION_BAND_PASS}"
                )))
            }
        };
        if !band.iter().all(|b| b.is_finite()) {
            return Err(incompatible("non-finite band-pass rates".into()));
        }
        if version == VERSION_BAND_PASS && band.iter().all(|b| *b == 0.0) {
            return Err(incompatible(format!(
                "a version {VERSION_BAND_PASS} file whose band-pass rates are all 0: a reservoir \
                 without band-pass neurons is version {VERSION}, and this one was not written so"
            )));
        }
        let reservoir = Reservoir::from_parts(w, w_in, bias, leak)
            .and_then(|r| r.with_band_pass(band))
            .map_err(|e| incompatible(e.to_string()))?;
        let readout =
            Readout::from_weights(n, c, w_out).map_err(|e| incompatible(e.to_string()))?;
        let provenance = meta
            .into_iter()
            .filter(|(k, _)| {
                !matches!(
                    k.as_str(),
                    "format"
                        | "version"
                        | "task"
                        | "d_t"
                        | "allow_none"
                        | "class_names"
                        | "input_names"
                        | "robot"
                        | "checksum"
                )
            })
            .collect();
        let model = Model {
            task,
            d_t,
            class_names,
            allow_none,
            reservoir,
            readout,
            normalizer: Normalizer { mean, std },
            robot,
            provenance,
        };
        model.validate().map_err(|e| incompatible(e.to_string()))?;
        Ok(model)
    }

    /// A streaming predictor borrowing the model: one reservoir step and readout per
    /// downsampled frame.
    pub fn predictor(&self) -> Predictor<&Model> {
        Predictor::new(self)
    }
}

/// A tensor as read: its dtype, shape and little-endian bytes.
pub type Tensor = (Dtype, Vec<usize>, Vec<u8>);

/// A tensor of a model file beyond the model's own ([`Model::save_with`]): its dtype, shape and
/// bytes, `None` if the file has none of that name. Read after [`Model::load`] accepted the
/// file (whose checksum covers it).
pub fn extra_tensor(path: &Path, name: &str) -> Result<Option<Tensor>, ModelError> {
    let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| ModelError::Damaged {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    Ok(st
        .tensor(name)
        .ok()
        .map(|t| (t.dtype(), t.shape().to_vec(), t.data().to_vec())))
}

/// Runs a model over a stream of (downsampled) inputs. Allocates nothing per step. The trainer's
/// offline predictions and the inference service's live ones both come from here. `M` is a
/// borrowed model (`&Model`) or an owned one (`Box<Model>`, which a service can replace).
pub struct Predictor<M: std::ops::Deref<Target = Model>> {
    model: M,
    state: State,
    u: Vec<f32>,
    scores: Vec<f32>,
}

impl<M: std::ops::Deref<Target = Model>> Predictor<M> {
    /// A predictor from x = 0.
    pub fn new(model: M) -> Predictor<M> {
        Predictor {
            state: model.reservoir.new_state(),
            u: vec![0.0; model.reservoir.inputs()],
            scores: vec![0.0; model.readout.classes()],
            model,
        }
    }

    /// The model.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Feeds one input (physical units) and returns the scores and the winner.
    ///
    /// # Panics
    /// If `input` is not the model's robot's length: callers check frames against the robot
    /// first (a shorter input would otherwise leave the last frame's values in place).
    pub fn step(&mut self, input: &[f32]) -> (&[f32], Option<usize>) {
        assert_eq!(
            input.len(),
            self.u.len(),
            "an input of {} values for a model of robot {} ({} values)",
            input.len(),
            self.model.robot.name,
            self.u.len()
        );
        self.model.normalizer.apply(input, &mut self.u);
        let x = self.model.reservoir.step(&mut self.state, &self.u);
        self.model.readout.apply(x, &mut self.scores);
        (&self.scores, winner(&self.scores, self.model.allow_none))
    }

    /// Back to x = 0.
    pub fn reset(&mut self) {
        self.state.reset();
    }

    /// The reservoir's outputs after the last step: what the readout read.
    pub fn output(&self) -> &[f32] {
        self.state.output()
    }

    /// The reservoir state x(t) and band-pass stage y(t) (empty without one), to save.
    pub fn state(&self) -> (&[f32], &[f32]) {
        (self.state.x(), self.state.y())
    }

    /// Continues from a saved state; false (changing nothing) if it is not this reservoir's size.
    pub fn restore(&mut self, x: &[f32], y: &[f32]) -> bool {
        self.state.set(x, y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::esn::{Precision, ReservoirConfig};

    fn model(connectivity: f64) -> Model {
        let reservoir = Reservoir::build(&ReservoirConfig {
            neurons: 64,
            connectivity,
            ..Default::default()
        })
        .unwrap();
        let w: Vec<f32> = (0..4 * 65)
            .map(|i| ((i * 7 % 13) as f32 - 6.0) / 10.0)
            .collect();
        Model {
            task: Task::Rooms,
            d_t: 20,
            class_names: vec!["1".into(), "2".into(), "3".into(), "4".into()],
            allow_none: false,
            reservoir,
            readout: Readout::from_weights(64, 4, w).unwrap(),
            normalizer: Normalizer {
                mean: vec![0.01; 10],
                std: vec![0.5; 10],
            },
            robot: Robot::epuck(0.15).unwrap(),
            provenance: HashMap::from([("lambda".to_string(), "0.1".to_string())]),
        }
    }

    fn inputs() -> Vec<Vec<f32>> {
        (0..200)
            .map(|t| (0..10).map(|j| ((t + j) % 7) as f32 / 7.0).collect())
            .collect()
    }

    #[test]
    fn save_and_load_give_identical_predictions() {
        let dir = tempfile::tempdir().unwrap();
        for (connectivity, precision) in [
            (1.0, Precision::Auto),
            (0.1, Precision::Auto),
            (1.0, Precision::F32),
            (0.1, Precision::F32),
        ] {
            let mut m = model(connectivity);
            if precision != Precision::Auto {
                m.reservoir = Reservoir::build(&ReservoirConfig {
                    neurons: 64,
                    connectivity,
                    precision,
                    ..Default::default()
                })
                .unwrap();
            }
            let path = dir.path().join("m.safetensors");
            m.save(&path).unwrap();
            let back = Model::load(&path).unwrap();
            assert_eq!(back, m);
            let (mut a, mut b) = (m.predictor(), back.predictor());
            for u in inputs() {
                let (sa, wa) = a.step(&u);
                let (sa, wa) = (sa.to_vec(), wa);
                let (sb, wb) = b.step(&u);
                assert_eq!(sa, sb);
                assert_eq!(wa, wb);
            }
        }
    }

    /// Writes `bytes` as `bad.safetensors` in `dir` and checks that loading it fails, naming
    /// the file and saying `needle`.
    fn refused(dir: &Path, bytes: &[u8], needle: &str) {
        let p = dir.join("bad.safetensors");
        std::fs::write(&p, bytes).unwrap();
        let e = Model::load(&p).unwrap_err().to_string();
        assert!(e.contains("bad.safetensors") && e.contains(needle), "{e}");
    }

    type Tensors = Vec<(String, Dtype, Vec<usize>, Vec<u8>)>;

    /// A model file's bytes rewritten by `f` (its metadata and tensors), with the checksum made
    /// again if the metadata still has one: a file as some writer could have made it.
    fn rewrite(
        bytes: &[u8],
        f: impl FnOnce(&mut HashMap<String, String>, &mut Tensors),
    ) -> Vec<u8> {
        let (_, header) = SafeTensors::read_metadata(bytes).unwrap();
        let mut meta = header.metadata().clone().unwrap_or_default();
        let st = SafeTensors::deserialize(bytes).unwrap();
        let mut tensors: Tensors = st
            .tensors()
            .into_iter()
            .map(|(k, t)| (k, t.dtype(), t.shape().to_vec(), t.data().to_vec()))
            .collect();
        f(&mut meta, &mut tensors);
        if meta.contains_key("checksum") {
            let sum = checksum(
                tensors
                    .iter()
                    .map(|(k, d, s, b)| (k.as_str(), *d, s.as_slice(), b.as_slice())),
                &meta,
            );
            meta.insert("checksum".into(), sum);
        }
        let views: Vec<(String, TensorView)> = tensors
            .iter()
            .map(|(k, d, s, b)| (k.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
            .collect();
        safetensors::serialize(views, Some(meta)).unwrap()
    }

    #[test]
    fn a_provenance_that_is_not_the_files_reservoir_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let config = ReservoirConfig {
            neurons: 64,
            ..Default::default()
        };
        let mut m = model(1.0);
        m.provenance
            .insert("reservoir".into(), serde_json::to_string(&config).unwrap());
        let p = dir.path().join("m.safetensors");
        m.save(&p).unwrap();
        Model::load(&p).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let with = |edit: &dyn Fn(&mut ReservoirConfig)| {
            rewrite(&bytes, |meta, _| {
                let mut c = config.clone();
                edit(&mut c);
                meta.insert("reservoir".into(), serde_json::to_string(&c).unwrap());
            })
        };
        refused(dir.path(), &with(&|c| c.neurons = 800), "says 800 neurons");
        refused(dir.path(), &with(&|c| c.inputs = 3), "and 3 inputs");
        refused(
            dir.path(),
            &with(&|c| c.leak_rates = vec![0.5]),
            "neuron 0's leak rate is 0.5",
        );
        // Band-pass neurons the tensors do not have, and rates that are not one per pool.
        let pools = config.leak_rates.len();
        refused(
            dir.path(),
            &with(&|c| c.band_rates = vec![0.001; pools]),
            "band-pass rate is 0.001",
        );
        refused(
            dir.path(),
            &with(&|c| c.band_rates = vec![0.0; pools + 1]),
            "band-pass rates for 64 neurons",
        );
        // Band rates of 0 are leaky neurons: the same reservoir.
        let zeros = with(&|c| c.band_rates = vec![0.0; pools]);
        let p0 = dir.path().join("zeros.safetensors");
        std::fs::write(&p0, &zeros).unwrap();
        Model::load(&p0).unwrap();
        // A setting this build does not read (or no longer has) is no reason to refuse.
        let extra = rewrite(&bytes, |meta, _| {
            let mut v: serde_json::Value = serde_json::to_value(&config).unwrap();
            v["precision"] = "float128".into();
            v["warp_factor"] = 9.into();
            meta.insert("reservoir".into(), v.to_string());
        });
        let pe = dir.path().join("extra.safetensors");
        std::fs::write(&pe, &extra).unwrap();
        Model::load(&pe).unwrap();
        let garbage = rewrite(&bytes, |meta, _| {
            meta.insert("reservoir".into(), "{\"neurons\": \"many\"}".into());
        });
        refused(dir.path(), &garbage, "not a reservoir's settings");
    }

    #[test]
    fn a_file_changed_after_it_was_written_is_refused_by_its_checksum() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        model(1.0).save(&path).unwrap();
        let good = std::fs::read(&path).unwrap();
        let header = u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
        // One weight of W_res changed by one unit: a valid model that predicts otherwise.
        let (_, meta) = SafeTensors::read_metadata(&good).unwrap();
        let (start, _) = meta.tensors()["w_res"].data_offsets;
        let mut bytes = good.clone();
        bytes[8 + header + start] ^= 1;
        let p = dir.path().join("flipped.safetensors");
        std::fs::write(&p, &bytes).unwrap();
        let e = Model::load(&p).unwrap_err().to_string();
        assert!(
            e.contains("flipped.safetensors") && e.contains("checksum"),
            "{e}"
        );
        // A metadata value changed: refused too (the checksum covers the metadata).
        let text = String::from_utf8_lossy(&good[8..8 + header]).into_owned();
        let at = text.find("\"d_t\":\"").unwrap() + 7;
        let mut bytes = good.clone();
        bytes[8 + at] = if bytes[8 + at] == b'1' { b'2' } else { b'1' };
        std::fs::write(&p, &bytes).unwrap();
        assert!(Model::load(&p)
            .unwrap_err()
            .to_string()
            .contains("checksum"));
        // A file without one is refused; so are the versions before the robot description
        // (version 3 had no checksum), with what to do.
        let none = rewrite(&good, |m, _| {
            m.remove("checksum");
        });
        std::fs::write(&p, &none).unwrap();
        assert!(Model::load(&p)
            .unwrap_err()
            .to_string()
            .contains("no 'checksum'"));
        for (version, checksum) in [("3", false), ("4", true)] {
            let old = rewrite(&good, |m, _| {
                if !checksum {
                    m.remove("checksum");
                }
                m.remove("robot");
                m.insert("version".into(), version.into());
            });
            std::fs::write(&p, &old).unwrap();
            let e = Model::load(&p).unwrap_err().to_string();
            assert!(
                e.contains(&format!("version {version}")) && e.contains("train it again"),
                "{e}"
            );
        }
    }

    #[test]
    fn damaged_truncated_and_incompatible_files_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        model(1.0).save(&path).unwrap();
        let good = std::fs::read(&path).unwrap();
        let check = |bytes: &[u8], needle: &str| refused(dir.path(), bytes, needle);
        check(&good[..good.len() / 2], "not a readable safetensors");
        check(&good[..5], "not a readable safetensors");
        check(b"not a model at all", "not a readable safetensors");
        let newer = rewrite(&good, |m, _| {
            m.insert("version".into(), "9".into());
        });
        check(&newer, "version 9");
        // The robot description is what the inputs are sized by.
        let other = rewrite(&good, |m, _| {
            let mut sinar = Robot::epuck(0.15).unwrap();
            sinar.ranges.truncate(5);
            m.insert("robot".into(), sinar.to_json());
        });
        check(&other, "are not robot epuck's values");
        let broken = rewrite(&good, |m, _| {
            m.insert("robot".into(), "{\"name\": 3}".into());
        });
        check(&broken, "not a robot description");
        // An int8 weight of -128 is outside the exact range.
        let m = model(1.0);
        let Weights::DenseInt8 { values, .. } = m.reservoir.weights() else {
            panic!("the default dense reservoir is int8")
        };
        let k = values.iter().position(|v| *v == 127 || *v == -127).unwrap();
        let bytes = rewrite(&good, |_, t| {
            let w = t.iter_mut().find(|t| t.0 == "w_res").unwrap();
            w.3[k] = 0x80;
        });
        check(&bytes, "outside -127..=127");
        let e = Model::load(&dir.path().join("missing.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.safetensors"), "{e}");
    }

    #[test]
    fn bfloat16_reservoirs_are_refused_with_what_to_do() {
        // A file with a bfloat16 W_res, as versions 2 and 3 could write (and this one never
        // does): the f32 one's tensors with w_res rounded to bfloat16 bits (dense), or
        // w_res.values (sparse).
        let dir = tempfile::tempdir().unwrap();
        for (connectivity, name) in [(1.0, "w_res"), (0.1, "w_res.values")] {
            let path = dir.path().join("m.safetensors");
            let mut m = model(connectivity);
            m.reservoir = Reservoir::build(&ReservoirConfig {
                neurons: 64,
                connectivity,
                precision: Precision::F32,
                ..Default::default()
            })
            .unwrap();
            m.save(&path).unwrap();
            let bytes = std::fs::read(&path).unwrap();
            let out = rewrite(&bytes, |_, tensors| {
                let t = tensors.iter_mut().find(|t| t.0 == name).unwrap();
                t.1 = Dtype::BF16;
                t.3 =
                    t.3.chunks_exact(4)
                        .flat_map(|c| {
                            ((u32::from_le_bytes(c.try_into().unwrap()) >> 16) as u16).to_le_bytes()
                        })
                        .collect();
            });
            std::fs::write(&path, out).unwrap();
            let e = Model::load(&path).unwrap_err().to_string();
            assert!(
                e.contains("m.safetensors")
                    && e.contains("bfloat16")
                    && e.contains("trainer train"),
                "{e}"
            );
        }
    }

    #[test]
    fn band_pass_models_round_trip_as_version_6_and_are_checked() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        for precision in [Precision::Auto, Precision::F32] {
            let mut m = model(1.0);
            m.reservoir = Reservoir::build(&ReservoirConfig {
                neurons: 64,
                leak_rates: vec![0.2, 1.0],
                band_rates: vec![0.02, 0.1],
                precision,
                ..Default::default()
            })
            .unwrap();
            m.save(&path).unwrap();
            let bytes = std::fs::read(&path).unwrap();
            let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
            assert_eq!(header.metadata().as_ref().unwrap()["version"], "6");
            let back = Model::load(&path).unwrap();
            assert_eq!(back, m);
            assert_eq!(back.reservoir.band_rates()[0], 0.02);
            let (mut a, mut b) = (m.predictor(), back.predictor());
            for u in inputs() {
                let sa = a.step(&u).0.to_vec();
                assert_eq!(sa, b.step(&u).0);
            }
            // The band-pass stage is part of the prediction: without it, other scores.
            let mut plain = model(1.0);
            plain.reservoir = Reservoir::build(&ReservoirConfig {
                neurons: 64,
                leak_rates: vec![0.2, 1.0],
                precision,
                ..Default::default()
            })
            .unwrap();
            let mut c = plain.predictor();
            let differs = inputs().iter().any(|u| {
                let sa = a.step(u).0.to_vec();
                sa != c.step(u).0
            });
            assert!(differs, "band-pass neurons changed nothing");
        }
        let good = std::fs::read(&path).unwrap();
        let check = |bytes: &[u8], needle: &str| refused(dir.path(), bytes, needle);
        // Version 5 with a band tensor (a reader of 5 alone would drop the stage): refused.
        check(
            &rewrite(&good, |m, _| {
                m.insert("version".into(), "5".into());
            }),
            "a 'band' tensor in a version 5 file",
        );
        // Version 6 without one, with every rate 0, or with a rate at or above the neuron's
        // leak rate.
        check(
            &rewrite(&good, |_, t| {
                let b = t.iter_mut().find(|t| t.0 == "band").unwrap();
                b.3.fill(0);
            }),
            "whose band-pass rates are all 0",
        );
        check(
            &rewrite(&good, |_, t| t.retain(|t| t.0 != "band")),
            "no tensor 'band'",
        );
        check(
            &rewrite(&good, |_, t| {
                let b = t.iter_mut().find(|t| t.0 == "band").unwrap();
                b.3[..4].copy_from_slice(&0.5f32.to_le_bytes());
            }),
            "band-pass rate 0.5 is not in [0, its leak rate 0.2)",
        );
        // A model without band-pass neurons is still version 5.
        model(1.0).save(&path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
        assert_eq!(header.metadata().as_ref().unwrap()["version"], "5");
    }

    #[test]
    fn normalizer_standardises() {
        let rows = vec![vec![1.0, 5.0], vec![3.0, 5.0]];
        let n = Normalizer::fit(&rows);
        assert_eq!(n.mean, vec![2.0, 5.0]);
        assert_eq!(n.std, vec![1.0, 1.0]); // the constant input gets 1
        let mut out = [0.0; 2];
        n.apply(&[3.0, 6.0], &mut out);
        assert_eq!(out, [1.0, 1.0]);
    }
}
