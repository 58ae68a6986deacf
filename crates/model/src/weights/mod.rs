//! Weight files: official LeLaN checkpoints (safetensors converted from the released `.pth`,
//! or the `.pth` itself) and our own native safetensors files.
//!
//! Official files keep the PyTorch names and layouts (reference §8): Linear weights are
//! `[out, in]` and transposed here, the fused attention `in_proj` is split into Q, K, V, fp16
//! becomes f32, and the stored-but-unused tensors ([`official::UNUSED_PREFIXES`]) are accepted
//! and listed in the [`LoadReport`]. Native files use our module paths, burn's layouts, f32,
//! and carry the [`LelanConfig`] as JSON metadata, so a file alone rebuilds its policy.

mod average;
mod error;
pub mod formula;
pub mod official;
pub mod pickle;
mod pth;
mod safetensors_io;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::tensor::{Device, Tensor, TensorData};

pub use average::{AVERAGED_FROM_KEY, average_native};
pub use error::WeightError;
pub use pth::{read_pth, read_pth_from};
pub use safetensors_io::{
    HostTensor, TensorFile, read_bytes, read_file, to_bytes, to_bytes_with_blobs, write_atomic,
};

use crate::config::LelanConfig;
use crate::policy::LelanPolicy;
use official::{Layout, expected_file_shape, official_key, unused_reason};

/// `__metadata__` key/value marking our native files.
pub const NATIVE_FORMAT: (&str, &str) = ("format", "lelan-rs/native-v1");
/// `__metadata__` key holding the config JSON in native files.
pub const CONFIG_KEY: &str = "lelan_config";
/// `__metadata__` key holding the text tower's config JSON in native files that carry one.
pub const TEXT_CONFIG_KEY: &str = "text_config";
/// Prefix of the text tower's tensors inside a native file.
pub const TEXT_PREFIX: &str = "text.";

/// What a load did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LoadReport {
    /// Parameters assigned.
    pub loaded: usize,
    /// Parameters converted from 16-bit floats.
    pub from_half: usize,
    /// File tensors accepted but not used, with the reason.
    pub ignored: Vec<(String, &'static str)>,
}

/// Which naming a file uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Naming {
    /// PyTorch names of the official code.
    Official,
    /// Our module paths.
    Native,
}

/// Native path, burn shape and whether it is a `Linear` weight, for every parameter.
pub fn parameter_paths<M: Module>(module: &M) -> Vec<(String, Vec<usize>, bool)> {
    struct Paths {
        path: Vec<String>,
        containers: Vec<String>,
        out: Vec<(String, Vec<usize>, bool)>,
    }
    impl ModuleVisitor for Paths {
        fn enter_module(&mut self, name: &str, container_type: &str) {
            self.path.push(name.to_owned());
            self.containers.push(container_type.to_owned());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
            self.containers.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let linear = self.containers.last().is_some_and(|c| c == "Struct:Linear")
                && self.path.last().is_some_and(|p| p == "weight");
            self.out
                .push((self.path.join("."), param.lazy_shape().to_vec(), linear));
        }
    }
    let mut v = Paths {
        path: Vec::new(),
        containers: Vec::new(),
        out: Vec::new(),
    };
    module.visit(&mut v);
    v.out
}

/// Assigns `values` (native path → our-layout f32 tensor) to the parameters; shapes were
/// checked by the caller.
fn assign<M: Module>(module: M, values: BTreeMap<String, HostTensor>, device: &Device) -> M {
    assign_with_ids(module, values, None, device)
}

/// Assigns `values` (native path → our-layout f32 tensor, shapes already checked) to the
/// parameters; with `ids`, each parameter also takes the [`ParamId`] recorded for its path,
/// so an optimiser state saved with the old module applies to the new one (training resume).
pub fn assign_with_ids<M: Module>(
    module: M,
    mut values: BTreeMap<String, HostTensor>,
    ids: Option<&BTreeMap<String, u64>>,
    device: &Device,
) -> M {
    struct Assign<'a> {
        path: Vec<String>,
        values: &'a mut BTreeMap<String, HostTensor>,
        ids: Option<&'a BTreeMap<String, u64>>,
        device: &'a Device,
    }
    impl ModuleMapper for Assign<'_> {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.path.push(name.to_owned());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
        }
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let key = self.path.join(".");
            let Some(t) = self.values.remove(&key) else {
                return param;
            };
            let data = TensorData::new(t.data, t.shape);
            let tensor = Tensor::<D>::from_data(data, self.device);
            let id = match self.ids.and_then(|ids| ids.get(&key)) {
                Some(&id) => ParamId::from(id),
                None => param.id,
            };
            param.transform_for_load(tensor, id)
        }
    }
    module.map(&mut Assign {
        path: Vec::new(),
        values: &mut values,
        ids,
        device,
    })
}

/// The [`ParamId`] of every parameter by native path (see [`assign_with_ids`]).
pub fn parameter_ids<M: Module>(module: &M) -> BTreeMap<String, u64> {
    struct Ids {
        path: Vec<String>,
        out: BTreeMap<String, u64>,
    }
    impl ModuleVisitor for Ids {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.path.push(name.to_owned());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.out.insert(self.path.join("."), param.id.val());
        }
    }
    let mut v = Ids {
        path: Vec::new(),
        out: BTreeMap::new(),
    };
    module.visit(&mut v);
    v.out
}

fn check_finite(path: &Path, key: &str, data: &[f32]) -> Result<(), WeightError> {
    let mut bad = data.iter().enumerate().filter(|(_, v)| !v.is_finite());
    if let Some((index, value)) = bad.next() {
        return Err(WeightError::NonFinite {
            path: path.to_owned(),
            key: key.to_owned(),
            index,
            value: *value,
            count: 1 + bad.count(),
        });
    }
    Ok(())
}

/// File key and layout of a native parameter path (`linear_weight`: it is the weight of a
/// burn `Linear`); `None` if the path has no counterpart (a programming error).
pub type KeyOf<'a> = &'a dyn Fn(&str, bool) -> Option<(String, Layout)>;

/// How a family of weight files names our parameters.
pub struct KeyMap<'a> {
    /// Where each parameter is in the file.
    pub key_of: KeyOf<'a>,
    /// Why a file key that no parameter uses may be ignored; `None` makes it an error.
    pub ignorable: &'a dyn Fn(&str) -> Option<&'static str>,
    /// Name of the graph, for messages.
    pub graph: &'a str,
}

/// Maps file tensors onto `module`, checking keys, shapes and values; on any error the module
/// is dropped and nothing is half-loaded.
pub fn apply_module<M: Module>(
    module: M,
    file: &BTreeMap<String, HostTensor>,
    keys: &KeyMap<'_>,
    path: &Path,
    device: &Device,
) -> Result<(M, LoadReport), WeightError> {
    let mut report = LoadReport::default();
    let mut used = BTreeSet::new();
    let mut values = BTreeMap::new();
    for (native, shape, linear) in parameter_paths(&module) {
        let (key, layout) = (keys.key_of)(&native, linear).unwrap_or_else(|| {
            panic!(
                "parameter `{native}` of {} has no file name: the key map is incomplete",
                keys.graph
            )
        });
        let expected = expected_file_shape(&shape, layout);
        let Some(t) = file.get(&key) else {
            return Err(WeightError::MissingKey {
                path: path.to_owned(),
                key,
                expected,
                hint: String::new(),
            });
        };
        if t.shape != expected {
            return Err(WeightError::ShapeMismatch {
                path: path.to_owned(),
                key,
                expected,
                found: t.shape.clone(),
            });
        }
        if !safetensors_io::is_float_dtype(&t.stored_dtype) {
            return Err(WeightError::UnsupportedDtype {
                path: path.to_owned(),
                key,
                dtype: t.stored_dtype.clone(),
            });
        }
        if used.insert(key.clone()) {
            check_finite(path, &key, &t.data)?;
            if t.stored_dtype == "F16" || t.stored_dtype == "BF16" {
                report.from_half += 1;
            }
        }
        let data = official::convert(&t.data, &t.shape, layout);
        values.insert(
            native,
            HostTensor {
                shape,
                data,
                stored_dtype: t.stored_dtype.clone(),
            },
        );
        report.loaded += 1;
    }
    let mut unexpected = Vec::new();
    for key in file.keys().filter(|k| !used.contains(*k)) {
        match (keys.ignorable)(key) {
            Some(why) => report.ignored.push((key.clone(), why)),
            None => unexpected.push(key.clone()),
        }
    }
    if !unexpected.is_empty() {
        return Err(WeightError::UnexpectedKeys {
            path: path.to_owned(),
            config: keys.graph.to_owned(),
            keys: unexpected,
            hint: String::new(),
        });
    }
    Ok((assign(module, values, device), report))
}

/// Maps file tensors onto a fresh policy of `config`, checking keys, shapes and values.
pub fn apply(
    config: &LelanConfig,
    file: &BTreeMap<String, HostTensor>,
    naming: Naming,
    path: &Path,
    device: &Device,
) -> Result<(LelanPolicy, LoadReport), WeightError> {
    config.validate().map_err(|reason| WeightError::BadConfig {
        path: path.to_owned(),
        reason,
    })?;
    let d_model = config.d_model;
    let official = move |native: &str, linear: bool| official_key(native, linear, d_model);
    let native = |native: &str, _: bool| Some((native.to_owned(), Layout::Same));
    let keys = match naming {
        Naming::Official => KeyMap {
            key_of: &official,
            ignorable: &unused_reason,
            graph: &config.name,
        },
        Naming::Native => KeyMap {
            key_of: &native,
            ignorable: &|k: &str| {
                k.starts_with(TEXT_PREFIX)
                    .then_some("text tower of a native bundle")
            },
            graph: &config.name,
        },
    };
    apply_module(config.init(device), file, &keys, path, device).map_err(|e| match e {
        WeightError::MissingKey { path, key, expected, .. } => {
            let hint = missing_hint(&key, file);
            WeightError::MissingKey { path, key, expected, hint }
        }
        WeightError::UnexpectedKeys { path, config, keys, .. } => {
            let hint = if keys.iter().any(|k| k.contains("obs_encoder") || k.contains("compress_obs_enc")) {
                "; the file has a history encoder: is it a lelan_col checkpoint? use the official_col config".to_owned()
            } else {
                String::new()
            };
            WeightError::UnexpectedKeys { path, config, keys, hint }
        }
        other => other,
    })
}

fn missing_hint(key: &str, file: &BTreeMap<String, HostTensor>) -> String {
    if key.contains("obs_encoder") || key.contains("compress_obs_enc") {
        return "; the file has no history encoder: is it a `lelan` checkpoint? use the official config".into();
    }
    if !file
        .keys()
        .any(|k| k.starts_with("vision_encoder.") || k.starts_with("dist_pred_net."))
    {
        if file.keys().any(|k| k.starts_with("module.")) {
            return "; keys start with `module.` (a DataParallel checkpoint): strip that prefix"
                .into();
        }
        return "; the file has no official LeLaN keys at all".into();
    }
    String::new()
}

/// The tensors of a `.pth` (detected by its zip magic) or safetensors file.
pub fn read_tensors(path: &Path) -> Result<BTreeMap<String, HostTensor>, WeightError> {
    if is_pth(path) {
        read_pth(path)
    } else {
        Ok(read_file(path)?.tensors)
    }
}

/// Loads an official checkpoint (`.safetensors` converted from the released `.pth`, or the
/// `.pth` itself) into a policy of `config` (`official()` or `official_col()`).
pub fn load_official(
    config: &LelanConfig,
    path: &Path,
    device: &Device,
) -> Result<(LelanPolicy, LoadReport), WeightError> {
    let tensors = read_tensors(path)?;
    apply(config, &tensors, Naming::Official, path, device)
}

/// Whether a path names a PyTorch checkpoint (by extension, then by the zip magic).
pub fn is_pth(path: &Path) -> bool {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    if matches!(ext, "pth" | "pt" | "ckpt" | "bin") {
        return true;
    }
    let mut magic = [0u8; 4];
    std::fs::File::open(path)
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut magic))
        .is_ok_and(|_| magic == *b"PK\x03\x04")
}

/// All parameters of a module as native-named host tensors.
pub fn native_tensors<M: Module>(module: &M) -> BTreeMap<String, HostTensor> {
    struct Collect {
        path: Vec<String>,
        out: BTreeMap<String, HostTensor>,
    }
    impl ModuleVisitor for Collect {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.path.push(name.to_owned());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let t = param.val();
            let shape = t.dims().to_vec();
            let data = t.into_data().try_into_vec_as::<f32>().unwrap_or_default();
            self.out
                .insert(self.path.join("."), HostTensor::new(shape, data));
        }
    }
    let mut c = Collect {
        path: Vec::new(),
        out: BTreeMap::new(),
    };
    module.visit(&mut c);
    c.out
}

/// A 64-bit FNV-1a hash of every parameter's path, shape and f32 bits: changes whenever any
/// weight does.
pub fn parameter_fingerprint<M: Module>(module: &M) -> u64 {
    let mut state: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            state = (state ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    };
    for (key, t) in native_tensors(module) {
        eat(format!("{key}{:?}", t.shape).as_bytes());
        for v in &t.data {
            eat(&v.to_bits().to_le_bytes());
        }
    }
    state
}

/// Saves a policy and the text tower it was trained with in one native file, atomically.
pub fn save_native_bundle(
    policy: &LelanPolicy,
    config: &LelanConfig,
    text: &crate::text::ClipTextTower,
    text_config: &crate::text::ClipTextConfig,
    path: &Path,
) -> Result<(), WeightError> {
    let bad = |e: serde_json::Error| WeightError::BadConfig {
        path: path.to_owned(),
        reason: e.to_string(),
    };
    let mut meta = BTreeMap::new();
    meta.insert(NATIVE_FORMAT.0.to_owned(), NATIVE_FORMAT.1.to_owned());
    meta.insert(
        CONFIG_KEY.to_owned(),
        serde_json::to_string(config).map_err(bad)?,
    );
    meta.insert(
        TEXT_CONFIG_KEY.to_owned(),
        serde_json::to_string(text_config).map_err(bad)?,
    );
    let mut tensors = native_tensors(policy);
    for (k, t) in native_tensors(text) {
        tensors.insert(format!("{TEXT_PREFIX}{k}"), t);
    }
    write_atomic(path, &to_bytes(&tensors, &meta))
}

/// The text tower config stored in a native bundle's metadata, if it carries one.
pub fn native_text_config(
    file: &TensorFile,
    path: &Path,
) -> Result<Option<crate::text::ClipTextConfig>, WeightError> {
    file.metadata
        .get(TEXT_CONFIG_KEY)
        .map(|json| {
            serde_json::from_str(json).map_err(|e| WeightError::BadConfig {
                path: path.to_owned(),
                reason: format!("bad `{TEXT_CONFIG_KEY}` metadata: {e}"),
            })
        })
        .transpose()
}

/// The text tower of a native bundle, if the file carries one.
pub fn native_text(
    file: &TensorFile,
    path: &Path,
    device: &Device,
) -> Result<Option<(crate::text::ClipTextConfig, crate::text::ClipTextTower)>, WeightError> {
    let Some(config) = native_text_config(file, path)? else {
        return Ok(None);
    };
    let key_of = |native: &str, _: bool| Some((format!("{TEXT_PREFIX}{native}"), Layout::Same));
    let ignorable = |key: &str| (!key.starts_with(TEXT_PREFIX)).then_some("policy tensor");
    let keys = KeyMap {
        key_of: &key_of,
        ignorable: &ignorable,
        graph: "text tower",
    };
    let (tower, _) = apply_module(config.init(device), &file.tensors, &keys, path, device)?;
    Ok(Some((config, tower)))
}

/// Saves a policy in the native format, atomically (a failed write keeps the old file).
pub fn save_native(
    policy: &LelanPolicy,
    config: &LelanConfig,
    path: &Path,
) -> Result<(), WeightError> {
    let mut meta = BTreeMap::new();
    meta.insert(NATIVE_FORMAT.0.to_owned(), NATIVE_FORMAT.1.to_owned());
    let json = serde_json::to_string(config).map_err(|e| WeightError::BadConfig {
        path: path.to_owned(),
        reason: e.to_string(),
    })?;
    meta.insert(CONFIG_KEY.to_owned(), json);
    write_atomic(path, &to_bytes(&native_tensors(policy), &meta))
}

/// The config stored in a native file's metadata, if it is one.
pub fn native_config(file: &TensorFile, path: &Path) -> Result<Option<LelanConfig>, WeightError> {
    if file.metadata.get(NATIVE_FORMAT.0).map(String::as_str) != Some(NATIVE_FORMAT.1) {
        return Ok(None);
    }
    let json = file
        .metadata
        .get(CONFIG_KEY)
        .ok_or_else(|| WeightError::BadConfig {
            path: path.to_owned(),
            reason: format!("native file without `{CONFIG_KEY}` metadata"),
        })?;
    serde_json::from_str(json)
        .map(Some)
        .map_err(|e| WeightError::BadConfig {
            path: path.to_owned(),
            reason: format!("bad `{CONFIG_KEY}` metadata: {e}"),
        })
}

/// Loads a native file: its own config, its own weights.
pub fn load_native(
    path: &Path,
    device: &Device,
) -> Result<(LelanConfig, LelanPolicy), WeightError> {
    let file = read_file(path)?;
    let config = required_native_config(&file, path)?;
    let (policy, _) = apply(&config, &file.tensors, Naming::Native, path, device)?;
    Ok((config, policy))
}

/// The policy config of a file that must be a native one: [`native_config`], with a file of
/// another format refused by name.
pub fn required_native_config(file: &TensorFile, path: &Path) -> Result<LelanConfig, WeightError> {
    native_config(file, path)?.ok_or_else(|| WeightError::BadConfig {
        path: path.to_owned(),
        reason: format!(
            "not a native lelan-rs file (metadata `{}` is not `{}`)",
            NATIVE_FORMAT.0, NATIVE_FORMAT.1
        ),
    })
}

/// A weight file loaded by [`load_any`]: the network, and the file it came from (for the
/// text tower a native bundle or an official checkpoint also holds).
#[derive(Debug)]
pub struct LoadedWeights {
    /// The network's config: the file's own (native), or the official one chosen.
    pub config: LelanConfig,
    /// The network.
    pub policy: LelanPolicy,
    /// What was loaded and ignored.
    pub report: LoadReport,
    /// The file's tensors and metadata (no metadata for `.pth`).
    pub file: TensorFile,
    /// Whether the file is a native one (our names, config in its metadata).
    pub native: bool,
}

/// Loads any weight file: native files bring their config; official files (`.pth` or
/// safetensors with PyTorch names) use `official_config`, or `official()` / `official_col()`
/// chosen by whether the file has a history encoder.
pub fn load_any(
    path: &Path,
    official_config: Option<&LelanConfig>,
    device: &Device,
) -> Result<LoadedWeights, WeightError> {
    let file = if is_pth(path) {
        TensorFile {
            tensors: read_pth(path)?,
            metadata: BTreeMap::new(),
        }
    } else {
        let file = read_file(path)?;
        if let Some(config) = native_config(&file, path)? {
            let (policy, report) = apply(&config, &file.tensors, Naming::Native, path, device)?;
            return Ok(LoadedWeights {
                config,
                policy,
                report,
                file,
                native: true,
            });
        }
        file
    };
    let config = match official_config {
        Some(c) => c.clone(),
        None if file
            .tensors
            .keys()
            .any(|k| k.starts_with("vision_encoder.obs_encoder.")) =>
        {
            LelanConfig::official_col()
        }
        None => LelanConfig::official(),
    };
    let (policy, report) = apply(&config, &file.tensors, Naming::Official, path, device)?;
    Ok(LoadedWeights {
        config,
        policy,
        report,
        file,
        native: false,
    })
}

/// Converts a `.pth` checkpoint to safetensors with the same names, every tensor contiguous
/// f32. Returns the number of tensors written.
pub fn convert_pth(input: &Path, output: &Path) -> Result<usize, WeightError> {
    let tensors = read_pth(input)?;
    let mut meta = BTreeMap::new();
    meta.insert("format".to_owned(), "pt".to_owned());
    write_atomic(output, &to_bytes(&tensors, &meta))?;
    Ok(tensors.len())
}
