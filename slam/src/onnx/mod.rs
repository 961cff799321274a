//! ONNX Runtime: loading the runtime library once per process, and running `f32` models.
//!
//! The learned parts of the engine that have public weights — DINOv2 features (docs/DESIGN.md §4.2) and
//! the metric depth prior of monocular sessions (§4.3) — run through ONNX Runtime. The runtime is
//! not linked at build time: `ort`'s `load-dynamic` feature opens `libonnxruntime.so` when the first
//! model is loaded, so the engine builds and runs without it and only sessions that configure a
//! model need it. The library comes from the `onnxruntime` Python wheel (`pip install
//! onnxruntime==1.31.1`; it is `onnxruntime/capi/libonnxruntime.so.*` inside the package).
//!
//! Where the library is found: [`OnnxRuntimeConfig::library_path`] (config key
//! [`LIBRARY_CONFIG_KEY`]) first, then the `ORT_DYLIB_PATH` environment variable ([`LIBRARY_ENV`]).
//! The path is checked before `ort` sees it: `ort` panics when it cannot open a library, and
//! a missing file must be an [`EngineError::Model`] that says what to set instead.
//!
//! One process holds one runtime: the first successful load fixes the library, and a later
//! request for a different library is refused with an error naming both paths.

pub mod depth;
pub(crate) mod preprocess;
#[cfg(test)]
pub(crate) mod tests;

use std::ffi::OsString;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ort::environment::Environment;
use ort::session::Session;
use ort::value::{Outlet, TensorElementType, TensorRef, ValueType};

use crate::EngineError;

/// The environment variable that names the ONNX Runtime shared library (the same one `ort` reads).
pub const LIBRARY_ENV: &str = "ORT_DYLIB_PATH";

/// The configuration key that names the ONNX Runtime shared library; it wins over [`LIBRARY_ENV`].
pub const LIBRARY_CONFIG_KEY: &str = "models.onnxruntime_library";

/// How to find and configure ONNX Runtime.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct OnnxRuntimeConfig {
    /// Path of `libonnxruntime.so` (config key [`LIBRARY_CONFIG_KEY`]); `None` falls back to the
    /// `ORT_DYLIB_PATH` environment variable.
    pub library_path: Option<PathBuf>,
    /// Threads ONNX Runtime may use inside one operator of one model; `0` keeps its default (one
    /// per core). Engine sessions share the machine, so servers should set this.
    pub intra_threads: usize,
}

/// Finds the ONNX Runtime library: the configured path first, then `ORT_DYLIB_PATH`.
///
/// A configured path that does not exist is an error even when the environment variable is set:
/// silently loading a different library than the one configured would hide the mistake.
pub fn resolve_library(config: &OnnxRuntimeConfig) -> Result<PathBuf, EngineError> {
    resolve_library_from(config.library_path.as_deref(), std::env::var_os(LIBRARY_ENV))
}

/// [`resolve_library`] with the environment passed in, so tests need not mutate the process
/// environment.
pub(crate) fn resolve_library_from(configured: Option<&Path>, env: Option<OsString>) -> Result<PathBuf, EngineError> {
    const INSTALL: &str = "install it with `pip install onnxruntime==1.31.1` and point at \
                           onnxruntime/capi/libonnxruntime.so.* inside the installed package";
    if let Some(path) = configured {
        if path.is_file() {
            return Ok(path.to_path_buf());
        }
        return Err(EngineError::Model(format!(
            "the ONNX Runtime library {} (config key `{LIBRARY_CONFIG_KEY}`) does not exist; {INSTALL}",
            path.display()
        )));
    }
    match env {
        Some(value) if !value.is_empty() => {
            let path = PathBuf::from(value);
            if path.is_file() {
                Ok(path)
            } else {
                Err(EngineError::Model(format!(
                    "the ONNX Runtime library {} (environment variable {LIBRARY_ENV}) does not exist; {INSTALL}",
                    path.display()
                )))
            }
        }
        _ => Err(EngineError::Model(format!(
            "no ONNX Runtime library configured: set `{LIBRARY_CONFIG_KEY}` in the config or the {LIBRARY_ENV} \
             environment variable to the path of libonnxruntime.so; {INSTALL}"
        ))),
    }
}

/// The process's ONNX Runtime: the library it was loaded from and the `ort` environment every
/// session is created in.
struct Runtime {
    library: PathBuf,
    environment: Environment,
}

static RUNTIME: OnceLock<Runtime> = OnceLock::new();
/// The library `ort` has opened, set as soon as `init_from` succeeds: `ort` keeps that library for
/// the life of the process even if creating the environment then fails, so a retry must not
/// believe it could switch to another one.
static OPENED_LIBRARY: OnceLock<PathBuf> = OnceLock::new();
/// Serialises initialisation: two sessions loading their first models at once must not race to
/// open the library.
static INIT_LOCK: Mutex<()> = Mutex::new(());

/// Whether two library paths name the same file (symlinks and relative paths resolved).
fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    }
}

/// Refuses a request for a library other than the one already loaded.
fn check_same_library(loaded: &Path, requested: &Path) -> Result<(), EngineError> {
    if same_file(loaded, requested) {
        Ok(())
    } else {
        Err(EngineError::Model(format!(
            "ONNX Runtime is already loaded from {} in this process and cannot be switched to {}; \
             use one library per process (config key `{LIBRARY_CONFIG_KEY}` / {LIBRARY_ENV})",
            loaded.display(),
            requested.display()
        )))
    }
}

/// Loads ONNX Runtime once per process and returns it.
fn runtime(config: &OnnxRuntimeConfig) -> Result<&'static Runtime, EngineError> {
    if let Some(runtime) = RUNTIME.get() {
        return reuse(runtime, config);
    }
    // A poisoned lock only means another thread panicked while holding it; the statics it guards
    // are set atomically, so their state is still consistent.
    let _guard = INIT_LOCK.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    if let Some(runtime) = RUNTIME.get() {
        return reuse(runtime, config);
    }
    let library = resolve_library(config)?;
    if let Some(opened) = OPENED_LIBRARY.get() {
        check_same_library(opened, &library)?;
    }
    let builder = ort::init_from(&library).map_err(|error| {
        EngineError::Model(format!("cannot load the ONNX Runtime library {}: {error}", library.display()))
    })?;
    // Record the library before building the environment: from here on `ort` has it open.
    let _ = OPENED_LIBRARY.set(library.clone());
    let environment = builder.with_name("scout").with_telemetry(false).build().map_err(|error| {
        EngineError::Model(format!("ONNX Runtime from {} failed to start: {error}", library.display()))
    })?;
    tracing::info!(library = %library.display(), "loaded ONNX Runtime");
    let _ = RUNTIME.set(Runtime { library, environment });
    RUNTIME.get().ok_or_else(|| EngineError::Model("ONNX Runtime initialisation did not complete".into()))
}

/// Returns the loaded runtime if `config` asks for the same library (or for none it can find:
/// the runtime that is loaded works, and failing then would help nobody).
fn reuse<'a>(runtime: &'a Runtime, config: &OnnxRuntimeConfig) -> Result<&'a Runtime, EngineError> {
    if let Ok(requested) = resolve_library(config) {
        check_same_library(&runtime.library, &requested)?;
    }
    Ok(runtime)
}

/// Loads ONNX Runtime (once per process) and returns the library it was loaded from.
///
/// Model loading calls this itself; call it early to report a missing runtime at start-up rather
/// than at the first keyframe.
pub fn init_runtime(config: &OnnxRuntimeConfig) -> Result<&'static Path, EngineError> {
    runtime(config).map(|runtime| runtime.library.as_path())
}

/// A dense `f32` tensor, row-major, with its shape.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorF32 {
    /// Dimensions, outermost first (`[1, 3, H, W]` for an NCHW image batch of one).
    pub shape: Vec<usize>,
    /// `shape.iter().product()` values.
    pub data: Vec<f32>,
}

impl TensorF32 {
    /// A tensor of `data` with `shape`; the lengths must agree.
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Result<Self, EngineError> {
        let expected: usize = shape.iter().product();
        if expected != data.len() {
            return Err(EngineError::InvalidInput(format!(
                "a tensor of shape {shape:?} needs {expected} values, got {}",
                data.len()
            )));
        }
        Ok(Self { shape, data })
    }
}

/// The declared name, element type and shape of a model input or output.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorSpec {
    /// The graph's name for it.
    pub name: String,
    /// Whether the element type is `f32` (the only type this module feeds or reads).
    pub is_f32: bool,
    /// Declared dimensions; `None` where the dimension is dynamic (named or unknown).
    pub dims: Vec<Option<usize>>,
}

impl TensorSpec {
    fn from_outlet(outlet: &Outlet) -> Self {
        let (is_f32, dims) = match outlet.dtype() {
            ValueType::Tensor { ty, shape, .. } => {
                (*ty == TensorElementType::Float32, shape.iter().map(|&d| usize::try_from(d).ok()).collect())
            }
            // Sequences, maps and optionals have no shape; an empty `dims` makes every image check fail.
            _ => (false, Vec::new()),
        };
        Self { name: outlet.name().to_string(), is_f32, dims }
    }
}

impl fmt::Display for TensorSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let dims: Vec<String> =
            self.dims.iter().map(|d| d.map_or_else(|| "?".to_string(), |d| d.to_string())).collect();
        write!(f, "`{}` [{}] {}", self.name, dims.join(", "), if self.is_f32 { "f32" } else { "non-f32" })
    }
}

/// Formats a list of specs for error messages.
fn describe(specs: &[TensorSpec]) -> String {
    if specs.is_empty() {
        return "none".into();
    }
    specs.iter().map(ToString::to_string).collect::<Vec<_>>().join(", ")
}

/// An ONNX model loaded into an ONNX Runtime session, with one `f32` input.
pub struct OnnxModel {
    session: Session,
    path: PathBuf,
    inputs: Vec<TensorSpec>,
    outputs: Vec<TensorSpec>,
}

impl fmt::Debug for OnnxModel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("OnnxModel")
            .field("path", &self.path)
            .field("inputs", &self.inputs)
            .field("outputs", &self.outputs)
            .finish_non_exhaustive()
    }
}

impl OnnxModel {
    /// Loads the model at `path`, loading ONNX Runtime first if this is the process's first model.
    ///
    /// Errors ([`EngineError::Model`]): the file does not exist, no runtime library can be found,
    /// or ONNX Runtime cannot parse the file as a model.
    pub fn load(path: &Path, runtime_config: &OnnxRuntimeConfig) -> Result<Self, EngineError> {
        // Checked before the runtime is needed so a typo in a model path is reported as such even
        // on a machine without ONNX Runtime.
        if !path.is_file() {
            return Err(EngineError::Model(format!("ONNX model file {} does not exist", path.display())));
        }
        let runtime = runtime(runtime_config)?;
        let session_error =
            |error: ort::Error| EngineError::Model(format!("cannot load ONNX model {}: {error}", path.display()));
        let mut builder = Session::builder(&runtime.environment).map_err(session_error)?;
        if runtime_config.intra_threads > 0 {
            builder = builder.with_intra_threads(runtime_config.intra_threads).map_err(|e| session_error(e.into()))?;
        }
        let session = builder.commit_from_file(path).map_err(|error| {
            EngineError::Model(format!(
                "cannot load ONNX model {} (is it an ONNX file? re-export it with tools/export_*.py): {error}",
                path.display()
            ))
        })?;
        let inputs = session.inputs().iter().map(TensorSpec::from_outlet).collect();
        let outputs = session.outputs().iter().map(TensorSpec::from_outlet).collect();
        Ok(Self { session, path: path.to_path_buf(), inputs, outputs })
    }

    /// The file the model was loaded from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The model's declared inputs.
    pub fn inputs(&self) -> &[TensorSpec] {
        &self.inputs
    }

    /// The model's declared outputs.
    pub fn outputs(&self) -> &[TensorSpec] {
        &self.outputs
    }

    /// Checks that the model takes exactly one `f32` NCHW RGB batch `[1 or ?, 3 or ?, H, W]` and
    /// returns its static `(height, width)` where the model fixes them (`None` where dynamic).
    pub fn require_image_input(&self) -> Result<(Option<usize>, Option<usize>), EngineError> {
        let wrong = || {
            EngineError::Model(format!(
                "ONNX model {} must take one f32 input [1, 3, H, W] (an RGB image, NCHW); its inputs are {}",
                self.path.display(),
                describe(&self.inputs)
            ))
        };
        let [input] = self.inputs.as_slice() else { return Err(wrong()) };
        let dims = input.dims.as_slice();
        match dims {
            [batch, channels, height, width]
                if input.is_f32 && matches!(batch, None | Some(1)) && matches!(channels, None | Some(3)) =>
            {
                if *height == Some(0) || *width == Some(0) {
                    return Err(wrong());
                }
                Ok((*height, *width))
            }
            _ => Err(wrong()),
        }
    }

    /// The index in [`outputs`](Self::outputs) of the output named `name`, or of the first output
    /// when `name` is `None`; it must be `f32`.
    pub fn output_index(&self, name: Option<&str>) -> Result<usize, EngineError> {
        let index = match name {
            Some(name) => self.outputs.iter().position(|o| o.name == name),
            None => (!self.outputs.is_empty()).then_some(0),
        };
        match index {
            Some(index) if self.outputs[index].is_f32 => Ok(index),
            _ => Err(EngineError::Model(format!(
                "ONNX model {} has no f32 output {}; its outputs are {}",
                self.path.display(),
                name.map_or_else(|| "at all".to_string(), |n| format!("named `{n}`")),
                describe(&self.outputs)
            ))),
        }
    }

    /// Runs the model on `input` (its single input) and returns every output, in declaration
    /// order; an output that is not `f32` comes back as `None`.
    ///
    /// The input's shape must agree with the declared static dimensions: the check gives a
    /// clearer message than ONNX Runtime's own.
    pub fn run(&mut self, input: &TensorF32) -> Result<Vec<Option<TensorF32>>, EngineError> {
        let spec = match self.inputs.as_slice() {
            [spec] => spec,
            _ => {
                return Err(EngineError::Model(format!(
                    "ONNX model {} must have exactly one input to run; it has {}",
                    self.path.display(),
                    describe(&self.inputs)
                )));
            }
        };
        let fits = spec.dims.len() == input.shape.len()
            && spec.dims.iter().zip(&input.shape).all(|(declared, given)| declared.is_none_or(|d| d == *given));
        if !fits {
            return Err(EngineError::InvalidInput(format!(
                "ONNX model {} expects input {spec}, got shape {:?}",
                self.path.display(),
                input.shape
            )));
        }
        let path = &self.path;
        let run_error =
            |error: ort::Error| EngineError::Model(format!("ONNX model {} failed: {error}", path.display()));
        let tensor = TensorRef::from_array_view((input.shape.as_slice(), input.data.as_slice())).map_err(run_error)?;
        let outputs = self.session.run(ort::inputs![tensor]).map_err(run_error)?;
        // Looked up by name rather than iterated so the result follows `self.outputs` exactly.
        let results = self
            .outputs
            .iter()
            .map(|spec| {
                let (shape, data) = outputs.get(&spec.name)?.try_extract_tensor::<f32>().ok()?;
                let shape = shape.iter().map(|&d| usize::try_from(d).unwrap_or(0)).collect();
                Some(TensorF32 { shape, data: data.to_vec() })
            })
            .collect();
        Ok(results)
    }
}
