//! Safe wrappers over Debian's MuJoCo 2.2 C library: with `nn::dnnl`, the only `unsafe` code of the crate.
//!
//! MuJoCo reports fatal errors through `mju_user_error`; its default prints and exits the
//! process. We install a hook that unwinds back to the Rust call that entered MuJoCo, where it
//! becomes a [`MjError::Runtime`] value. Warnings (numerical instability among them) are
//! counted per `mjData` by MuJoCo itself; [`Data::step`] reports them as [`StepStatus`].

use std::any::Any;
use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::ptr::NonNull;
use std::sync::{Arc, Mutex, OnceLock};

/// The bindgen-generated C API of MuJoCo 2.2 (`mujoco/mujoco.h`).
#[allow(
    non_upper_case_globals,
    non_camel_case_types,
    non_snake_case,
    dead_code,
    clippy::all
)]
pub mod ffi {
    include!(concat!(env!("OUT_DIR"), "/mujoco_bindings.rs"));
}

/// Errors raised by MuJoCo, as values.
#[derive(Debug, Clone, thiserror::Error)]
pub enum MjError {
    /// The XML model could not be loaded or compiled; `message` is MuJoCo's own text.
    #[error("{}: MuJoCo could not load the model: {message}", path.display())]
    Load { path: PathBuf, message: String },
    /// The header the crate was built against and the library loaded at run time differ.
    #[error("MuJoCo version mismatch: built against headers {header}, running library {library}")]
    Version { header: u32, library: i32 },
    /// `mju_error` was raised during a call (the data has been reset).
    #[error("MuJoCo error: {0}")]
    Runtime(String),
    /// A name looked up in the model does not exist.
    #[error("model has no {kind} named `{name}`")]
    UnknownName { kind: &'static str, name: String },
}

/// The payload carried by the unwinding error hook.
struct MjPanic(String);

thread_local! {
    /// The last warning MuJoCo printed on this thread.
    static LAST_WARNING: RefCell<Option<String>> = const { RefCell::new(None) };
}

/// Error hook: unwinds to the innermost [`guarded`] call on this thread.
extern "C-unwind" fn error_hook(msg: *const c_char) {
    // SAFETY: MuJoCo passes a NUL-terminated message that lives for the duration of the call.
    let text = unsafe { CStr::from_ptr(msg) }
        .to_string_lossy()
        .into_owned();
    // resume_unwind skips the panic hook, so nothing is printed.
    resume_unwind(Box::new(MjPanic(text)));
}

/// Warning hook: keeps the text instead of printing it or writing MUJOCO_LOG.TXT.
extern "C-unwind" fn warning_hook(msg: *const c_char) {
    // SAFETY: as in `error_hook`.
    let text = unsafe { CStr::from_ptr(msg) }
        .to_string_lossy()
        .into_owned();
    LAST_WARNING.with(|w| *w.borrow_mut() = Some(text));
}

/// The last warning text MuJoCo raised on this thread, if any (and clears it).
pub fn take_last_warning() -> Option<String> {
    LAST_WARNING.with(|w| w.borrow_mut().take())
}

/// Checks the library version against the headers and installs the error/warning hooks.
/// Called by every constructor; cheap after the first call.
pub fn init() -> Result<(), MjError> {
    static INIT: OnceLock<Result<(), MjError>> = OnceLock::new();
    INIT.get_or_init(|| {
        // SAFETY: mj_version has no preconditions.
        let library = unsafe { ffi::mj_version() };
        let header = ffi::mjVERSION_HEADER;
        if library as i64 != header as i64 {
            return Err(MjError::Version { header, library });
        }
        // SAFETY: the hooks are plain global function pointers, set once before any other
        // MuJoCo call of ours. Every MuJoCo entry point and hook type is bound with the C-unwind
        // ABI (build.rs), so the error hook may unwind through MuJoCo's frames.
        unsafe {
            ffi::mju_user_error = Some(error_hook);
            ffi::mju_user_warning = Some(warning_hook);
        }
        Ok(())
    })
    .clone()
}

/// Runs a MuJoCo call, turning an unwinding `mju_error` into an error value.
fn guarded<T>(call: impl FnOnce() -> T) -> Result<T, MjError> {
    catch_unwind(AssertUnwindSafe(call)).map_err(|payload: Box<dyn Any + Send>| {
        match payload.downcast::<MjPanic>() {
            Ok(mj) => MjError::Runtime(mj.0),
            // A genuine Rust panic inside the closure: not ours to swallow.
            Err(other) => resume_unwind(other),
        }
    })
}

/// Raises `mju_error(message)` inside MuJoCo and returns what the installed hook made of it: a
/// self-check that MuJoCo's fatal errors become values on this thread rather than an exit.
pub fn raise_error(message: &str) -> Result<(), MjError> {
    init()?;
    let text = CString::new(message.replace('\0', " ")).expect("NUL bytes were replaced");
    // SAFETY: mju_error takes a NUL-terminated string; the hook unwinds back to `guarded`.
    guarded(|| unsafe { ffi::mju_error(text.as_ptr()) })
}

/// The XML loader and compiler keep global state: one model load at a time.
static LOAD_LOCK: Mutex<()> = Mutex::new(());

/// A compiled MuJoCo model (`mjModel`), read-only once loaded.
pub struct Model {
    ptr: NonNull<ffi::mjModel>,
    path: PathBuf,
}

// SAFETY: an mjModel is never written after compilation; MuJoCo's stepping functions only read
// it, so sharing it between threads (each with its own mjData) is sound.
unsafe impl Send for Model {}
// SAFETY: see `Send`; all access through `&Model` is read-only.
unsafe impl Sync for Model {}

impl Model {
    /// Loads and compiles an MJCF file. MuJoCo's error text becomes [`MjError::Load`].
    pub fn from_xml(path: &Path) -> Result<Arc<Model>, MjError> {
        init()?;
        let load_err = |message: String| MjError::Load {
            path: path.to_path_buf(),
            message,
        };
        if !path.is_file() {
            return Err(load_err("no such file".into()));
        }
        let c_path = CString::new(path.as_os_str().as_encoded_bytes())
            .map_err(|_| load_err("path contains a NUL byte".into()))?;
        let mut error = vec![0 as c_char; 1000];
        let _lock = LOAD_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        // SAFETY: c_path is NUL-terminated, vfs may be NULL, and the buffer length is passed.
        let raw = guarded(|| unsafe {
            ffi::mj_loadXML(
                c_path.as_ptr(),
                std::ptr::null(),
                error.as_mut_ptr(),
                error.len() as i32,
            )
        })
        .map_err(|e| load_err(e.to_string()))?;
        let ptr = NonNull::new(raw).ok_or_else(|| {
            // SAFETY: MuJoCo NUL-terminates the message within the buffer it was given.
            let text = unsafe { CStr::from_ptr(error.as_ptr()) };
            let text = text.to_string_lossy();
            // MuJoCo's message spans lines ("XML Error: ...\nElement 'motor', line 49").
            let lines: Vec<&str> = text
                .lines()
                .map(str::trim)
                .filter(|l| !l.is_empty())
                .collect();
            load_err(lines.join("; "))
        })?;
        Ok(Arc::new(Model {
            ptr,
            path: path.to_path_buf(),
        }))
    }

    fn raw(&self) -> &ffi::mjModel {
        // SAFETY: ptr is a live mjModel owned by self until Drop.
        unsafe { self.ptr.as_ref() }
    }

    /// The file this model was loaded from.
    pub fn path(&self) -> &Path {
        &self.path
    }
    /// Number of generalised coordinates.
    pub fn nq(&self) -> usize {
        self.raw().nq as usize
    }
    /// Number of degrees of freedom.
    pub fn nv(&self) -> usize {
        self.raw().nv as usize
    }
    /// Number of actuators.
    pub fn nu(&self) -> usize {
        self.raw().nu as usize
    }
    /// Number of bodies, the world included.
    pub fn nbody(&self) -> usize {
        self.raw().nbody as usize
    }
    /// Simulation timestep in seconds.
    pub fn timestep(&self) -> f64 {
        self.raw().opt.timestep
    }
    /// Reference configuration `qpos0` (length nq).
    pub fn qpos0(&self) -> &[f64] {
        // SAFETY: qpos0 is an array of nq doubles owned by the model.
        unsafe { std::slice::from_raw_parts(self.raw().qpos0, self.nq()) }
    }
    /// Actuator control ranges, `[lo, hi]` per actuator.
    pub fn ctrl_range(&self) -> Vec<[f64; 2]> {
        // SAFETY: actuator_ctrlrange is an nu x 2 array of doubles owned by the model.
        let flat =
            unsafe { std::slice::from_raw_parts(self.raw().actuator_ctrlrange, 2 * self.nu()) };
        flat.chunks_exact(2).map(|c| [c[0], c[1]]).collect()
    }
    /// Index of the body with this name.
    pub fn body_id(&self, name: &str) -> Result<usize, MjError> {
        let unknown = || MjError::UnknownName {
            kind: "body",
            name: name.to_string(),
        };
        let c_name = CString::new(name).map_err(|_| unknown())?;
        // SAFETY: the model is live and c_name is NUL-terminated.
        let id = unsafe {
            ffi::mj_name2id(
                self.ptr.as_ptr(),
                ffi::mjtObj__mjOBJ_BODY as i32,
                c_name.as_ptr(),
            )
        };
        usize::try_from(id).map_err(|_| unknown())
    }
}

impl Drop for Model {
    fn drop(&mut self) {
        // SAFETY: ptr came from mj_loadXML and every Data holds an Arc to this model, so none
        // outlives it.
        unsafe { ffi::mj_deleteModel(self.ptr.as_ptr()) }
    }
}

/// What a step observed besides the new state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StepStatus {
    /// MuJoCo detected a bad qpos/qvel/qacc and reset the data itself: the episode is void.
    pub unstable: bool,
}

/// Simulation state (`mjData`) of one environment, bound to its model.
pub struct Data {
    ptr: NonNull<ffi::mjData>,
    model: Arc<Model>,
}

// SAFETY: an mjData is owned by exactly one Data value and only touched through &mut self
// (or &self for reads), so moving it to another thread is sound.
unsafe impl Send for Data {}

/// Warnings that mean the simulation diverged.
const INSTABILITY_WARNINGS: [u32; 3] = [
    ffi::mjtWarning__mjWARN_BADQPOS,
    ffi::mjtWarning__mjWARN_BADQVEL,
    ffi::mjtWarning__mjWARN_BADQACC,
];

impl Data {
    /// Allocates simulation data for `model` (in its reference configuration).
    pub fn new(model: Arc<Model>) -> Result<Data, MjError> {
        init()?;
        // SAFETY: the model is live; mj_makeData returns NULL on allocation failure.
        let raw = guarded(|| unsafe { ffi::mj_makeData(model.ptr.as_ptr()) })?;
        let ptr = NonNull::new(raw)
            .ok_or_else(|| MjError::Runtime("mj_makeData could not allocate".into()))?;
        let mut data = Data { ptr, model };
        data.forward()?;
        Ok(data)
    }

    /// The model this data simulates.
    pub fn model(&self) -> &Arc<Model> {
        &self.model
    }

    fn raw(&self) -> &ffi::mjData {
        // SAFETY: ptr is a live mjData owned by self.
        unsafe { self.ptr.as_ref() }
    }

    /// Generalised positions (length nq).
    pub fn qpos(&self) -> &[f64] {
        // SAFETY: qpos is an array of nq doubles owned by the data.
        unsafe { std::slice::from_raw_parts(self.raw().qpos, self.model.nq()) }
    }
    /// Generalised velocities (length nv).
    pub fn qvel(&self) -> &[f64] {
        // SAFETY: qvel is an array of nv doubles owned by the data.
        unsafe { std::slice::from_raw_parts(self.raw().qvel, self.model.nv()) }
    }
    /// Position of a body's frame in world coordinates (`xpos`, metres).
    pub fn body_xpos(&self, body: usize) -> [f64; 3] {
        assert!(body < self.model.nbody(), "body index out of range");
        // SAFETY: xpos is an nbody x 3 array of doubles and body < nbody.
        let p = unsafe { std::slice::from_raw_parts(self.raw().xpos.add(3 * body), 3) };
        [p[0], p[1], p[2]]
    }
    /// External contact wrenches per body (`cfrc_ext`, nbody x 6), valid after a step.
    pub fn cfrc_ext(&self) -> &[f64] {
        // SAFETY: cfrc_ext is an nbody x 6 array of doubles owned by the data.
        unsafe { std::slice::from_raw_parts(self.raw().cfrc_ext, 6 * self.model.nbody()) }
    }

    /// Resets to the model's reference state (`mj_resetData`), then sets `qpos`/`qvel` and runs
    /// `mj_forward` so that derived quantities (`xpos`) match the new state.
    pub fn reset_to(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<(), MjError> {
        let (nq, nv) = (self.model.nq(), self.model.nv());
        if qpos.len() != nq || qvel.len() != nv {
            return Err(MjError::Runtime(format!(
                "state has qpos {} / qvel {} values, model needs {nq} / {nv}",
                qpos.len(),
                qvel.len()
            )));
        }
        let (m, d) = (self.model.ptr.as_ptr(), self.ptr.as_ptr());
        // SAFETY: model and data are live and belong together; qpos/qvel have nq/nv entries.
        unsafe {
            ffi::mj_resetData(m, d);
            std::ptr::copy_nonoverlapping(qpos.as_ptr(), (*d).qpos, nq);
            std::ptr::copy_nonoverlapping(qvel.as_ptr(), (*d).qvel, nv);
        }
        self.forward()
    }

    /// Recomputes derived quantities from the state (`mj_forward`).
    pub fn forward(&mut self) -> Result<(), MjError> {
        let (m, d) = (self.model.ptr.as_ptr(), self.ptr.as_ptr());
        // SAFETY: model and data are live and belong together.
        self.recover(guarded(|| unsafe { ffi::mj_forward(m, d) }))
    }

    /// One environment step: writes `ctrl`, runs `mj_step` `frame_skip` times, then
    /// `mj_rnePostConstraint` (which fills `cfrc_ext`).
    pub fn step(&mut self, ctrl: &[f64], frame_skip: usize) -> Result<StepStatus, MjError> {
        let nu = self.model.nu();
        assert_eq!(ctrl.len(), nu, "ctrl length must equal the model's nu");
        let (m, d) = (self.model.ptr.as_ptr(), self.ptr.as_ptr());
        let before = self.instability_count();
        // SAFETY: model and data are live and belong together; ctrl has nu entries.
        let result = guarded(|| unsafe {
            std::ptr::copy_nonoverlapping(ctrl.as_ptr(), (*d).ctrl, nu);
            for _ in 0..frame_skip {
                ffi::mj_step(m, d);
            }
            ffi::mj_rnePostConstraint(m, d);
        });
        self.recover(result)?;
        Ok(StepStatus {
            unstable: self.instability_count() != before,
        })
    }

    /// Sum of MuJoCo's instability warning counters for this data.
    fn instability_count(&self) -> i64 {
        let warnings = &self.raw().warning;
        INSTABILITY_WARNINGS
            .iter()
            .map(|&w| warnings[w as usize].number as i64)
            .sum()
    }

    /// After an error the data may be half-updated (its stack mark is lost): reset it.
    fn recover(&mut self, result: Result<(), MjError>) -> Result<(), MjError> {
        if result.is_err() {
            let (m, d) = (self.model.ptr.as_ptr(), self.ptr.as_ptr());
            // SAFETY: resetting live data restores a consistent state; it raises no errors.
            unsafe { ffi::mj_resetData(m, d) };
        }
        result
    }

    /// The raw physics step the environment is built on: write `ctrl`, `frame_skip` x
    /// `mj_step`, then `mj_rnePostConstraint`, with no checks. The yardstick of `envs bench`.
    pub fn bare_step(&mut self, ctrl: &[f64], frame_skip: usize) {
        let nu = self.model.nu();
        assert_eq!(ctrl.len(), nu, "ctrl length must equal the model's nu");
        let (m, d) = (self.model.ptr.as_ptr(), self.ptr.as_ptr());
        // SAFETY: model and data are live and belong together; ctrl has nu entries.
        unsafe {
            std::ptr::copy_nonoverlapping(ctrl.as_ptr(), (*d).ctrl, nu);
            for _ in 0..frame_skip {
                ffi::mj_step(m, d);
            }
            ffi::mj_rnePostConstraint(m, d);
        }
    }
}

impl Drop for Data {
    fn drop(&mut self) {
        // SAFETY: ptr came from mj_makeData and is freed exactly once.
        unsafe { ffi::mj_deleteData(self.ptr.as_ptr()) }
    }
}
