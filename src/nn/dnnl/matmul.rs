//! oneDNN's matmul primitive for one shape, with a layer's bias and ReLU as post-ops and a
//! float32 or bf16 output: what `bench matmul` times against the update's path (the `gemm`
//! entry points, then our own pass). Not used by training.

use super::{ffi, set_threads, DnnlStatus};
use std::ffi::{c_void, CStr};
use std::ptr;

/// What one [`Matmul`] computes: row-major `op(a) op(b)` with `op(a)` (m, k) and `op(b)`
/// (k, n), as [`super::sgemm`] reads `trans` and `dims`.
#[derive(Clone, Copy, Debug)]
pub struct MatmulShape {
    pub trans: (bool, bool),
    pub dims: (usize, usize, usize),
    /// bf16 operands (their bits), else float32.
    pub bf16: bool,
    /// A float32 bias of n values added to every row, then ReLU, as post-ops.
    pub bias_relu: bool,
    /// The output as bf16 bits (rounded by oneDNN), else float32.
    pub bf16_output: bool,
}

/// A matmul primitive ready to run on one thread; freed on drop.
pub struct Matmul {
    shape: MatmulShape,
    engine: ffi::dnnl_engine_t,
    stream: ffi::dnnl_stream_t,
    descriptors: [ffi::dnnl_memory_desc_t; 4],
    primitive_desc: ffi::dnnl_primitive_desc_t,
    primitive: ffi::dnnl_primitive_t,
}

/// `Err` for a status other than success.
fn check(status: ffi::dnnl_status_t) -> Result<(), DnnlStatus> {
    match status {
        ffi::dnnl_status_t_dnnl_success => Ok(()),
        other => Err(DnnlStatus(other)),
    }
}

/// A 2-D memory descriptor of `rows` x `cols` (logical), stored row-major or (`transposed`)
/// as its transpose is.
fn descriptor(
    rows: usize,
    cols: usize,
    bf16: bool,
    transposed: bool,
) -> Result<ffi::dnnl_memory_desc_t, DnnlStatus> {
    let dims = [rows as ffi::dnnl_dim_t, cols as ffi::dnnl_dim_t];
    let data_type = match bf16 {
        true => ffi::dnnl_data_type_t_dnnl_bf16,
        false => ffi::dnnl_data_type_t_dnnl_f32,
    };
    let tag = match transposed {
        true => ffi::dnnl_format_tag_t_dnnl_ba,
        false => ffi::dnnl_format_tag_t_dnnl_ab,
    };
    let mut desc = std::mem::MaybeUninit::<ffi::dnnl_memory_desc_t>::zeroed();
    // SAFETY: `desc` is writable memory of the descriptor's size and `dims` holds the 2
    // dimensions `ndims` names; oneDNN fills the descriptor and keeps no pointer.
    check(unsafe {
        ffi::dnnl_memory_desc_init_by_tag(desc.as_mut_ptr(), 2, dims.as_ptr(), data_type, tag)
    })?;
    // SAFETY: a successful call initialised it (and it was zeroed before).
    Ok(unsafe { desc.assume_init() })
}

impl Matmul {
    /// The primitive for `shape`: `Err` with oneDNN's status where it has none (3,
    /// `dnnl_unimplemented`, for bf16 on a CPU without bf16 instructions).
    pub fn new(shape: MatmulShape) -> Result<Matmul, DnnlStatus> {
        let (m, n, k) = shape.dims;
        let descriptors = [
            descriptor(m, k, shape.bf16, shape.trans.0)?,
            descriptor(k, n, shape.bf16, shape.trans.1)?,
            descriptor(1, n, false, false)?,
            descriptor(m, n, shape.bf16_output, false)?,
        ];
        let mut matmul = Matmul {
            shape,
            engine: ptr::null_mut(),
            stream: ptr::null_mut(),
            descriptors,
            primitive_desc: ptr::null_mut(),
            primitive: ptr::null_mut(),
        };
        super::current_isa();
        // SAFETY: every handle is created into a field of `matmul` before it is used, and
        // `Drop` destroys the non-null ones; the descriptors outlive the calls that read
        // them; the attribute and post-ops are destroyed here once the primitive descriptor
        // (which copies them) exists.
        unsafe {
            check(ffi::dnnl_engine_create(
                &mut matmul.engine,
                ffi::dnnl_engine_kind_t_dnnl_cpu,
                0,
            ))?;
            check(ffi::dnnl_stream_create(
                &mut matmul.stream,
                matmul.engine,
                ffi::dnnl_stream_flags_t_dnnl_stream_default_flags,
            ))?;
            let mut op = std::mem::MaybeUninit::<ffi::dnnl_matmul_desc_t>::zeroed();
            let [a, b, bias, c] = &matmul.descriptors;
            let bias = match shape.bias_relu {
                true => bias as *const _,
                false => ptr::null(),
            };
            check(ffi::dnnl_matmul_desc_init(op.as_mut_ptr(), a, b, bias, c))?;
            let mut attr: ffi::dnnl_primitive_attr_t = ptr::null_mut();
            check(ffi::dnnl_primitive_attr_create(&mut attr))?;
            let mut post_ops: ffi::dnnl_post_ops_t = ptr::null_mut();
            let made = check(ffi::dnnl_post_ops_create(&mut post_ops))
                .and_then(|()| match shape.bias_relu {
                    true => check(ffi::dnnl_post_ops_append_eltwise(
                        post_ops,
                        1.0,
                        ffi::dnnl_alg_kind_t_dnnl_eltwise_relu,
                        0.0,
                        0.0,
                    )),
                    false => Ok(()),
                })
                .and_then(|()| check(ffi::dnnl_primitive_attr_set_post_ops(attr, post_ops)))
                .and_then(|()| {
                    check(ffi::dnnl_primitive_desc_create(
                        &mut matmul.primitive_desc,
                        op.as_ptr().cast(),
                        attr,
                        matmul.engine,
                        ptr::null(),
                    ))
                });
            if !post_ops.is_null() {
                ffi::dnnl_post_ops_destroy(post_ops);
            }
            ffi::dnnl_primitive_attr_destroy(attr);
            made?;
            check(ffi::dnnl_primitive_create(
                &mut matmul.primitive,
                matmul.primitive_desc,
            ))?;
        }
        Ok(matmul)
    }

    /// oneDNN's name for the implementation it chose (e.g. `gemm:jit`, `brg:avx512_core_amx`).
    pub fn implementation(&self) -> String {
        let mut name: *const std::ffi::c_char = ptr::null();
        // SAFETY: the query writes one C string pointer, owned by the primitive descriptor,
        // which outlives this copy of it.
        let status = unsafe {
            ffi::dnnl_primitive_desc_query(
                self.primitive_desc,
                ffi::dnnl_query_t_dnnl_query_impl_info_str,
                0,
                (&mut name as *mut *const std::ffi::c_char).cast(),
            )
        };
        if status != ffi::dnnl_status_t_dnnl_success || name.is_null() {
            return "unknown".into();
        }
        // SAFETY: a non-null result of the query is a NUL-terminated string.
        unsafe { CStr::from_ptr(name) }
            .to_string_lossy()
            .into_owned()
    }

    /// Runs the product on one thread: `a`, `b` as [`MatmulShape`] says (f32 values, or bf16
    /// bits as `u16`), `bias` (n values, read only with `bias_relu`), into `out` (m x n values:
    /// f32, or bf16 bits).
    pub fn run<T: Copy, O: Copy>(
        &self,
        a: &[T],
        b: &[T],
        bias: &[f32],
        out: &mut [O],
    ) -> Result<(), DnnlStatus> {
        let (m, n, k) = self.shape.dims;
        let size = |bf16: bool| if bf16 { 2 } else { 4 };
        assert_eq!(
            std::mem::size_of::<T>(),
            size(self.shape.bf16),
            "matmul: operand type"
        );
        assert_eq!(
            std::mem::size_of::<O>(),
            size(self.shape.bf16_output),
            "matmul: output type"
        );
        assert_eq!(a.len(), m * k, "matmul: a holds m x k values");
        assert_eq!(b.len(), k * n, "matmul: b holds k x n values");
        assert_eq!(out.len(), m * n, "matmul: out holds m x n values");
        assert!(
            !self.shape.bias_relu || bias.len() == n,
            "matmul: n bias values"
        );
        set_threads(1);
        let handles: [*mut c_void; 4] = [
            a.as_ptr() as *mut c_void,
            b.as_ptr() as *mut c_void,
            bias.as_ptr() as *mut c_void,
            out.as_mut_ptr().cast(),
        ];
        let kinds = [
            ffi::DNNL_ARG_SRC,
            ffi::DNNL_ARG_WEIGHTS,
            ffi::DNNL_ARG_BIAS,
            ffi::DNNL_ARG_DST,
        ];
        let mut memories: Vec<ffi::dnnl_memory_t> = Vec::with_capacity(4);
        let mut args = Vec::with_capacity(4);
        let mut result = Ok(());
        for ((desc, &handle), &kind) in self.descriptors.iter().zip(&handles).zip(&kinds) {
            if kind == ffi::DNNL_ARG_BIAS && !self.shape.bias_relu {
                continue;
            }
            let mut memory: ffi::dnnl_memory_t = ptr::null_mut();
            // SAFETY: `handle` points at a buffer of the size `desc` describes (asserted
            // above); the memory object only wraps it, and is destroyed below.
            result =
                check(unsafe { ffi::dnnl_memory_create(&mut memory, desc, self.engine, handle) });
            if result.is_err() {
                break;
            }
            memories.push(memory);
            args.push(ffi::dnnl_exec_arg_t {
                arg: kind as std::ffi::c_int,
                memory,
            });
        }
        if result.is_ok() {
            // SAFETY: the arguments wrap live buffers of the primitive's shapes; oneDNN reads
            // the sources, writes only `out`, and is done with all of them after the wait;
            // the wait runs even when the execution failed, so nothing is pending below.
            result = unsafe {
                let executed = check(ffi::dnnl_primitive_execute(
                    self.primitive,
                    self.stream,
                    args.len() as std::ffi::c_int,
                    args.as_ptr(),
                ));
                executed.and(check(ffi::dnnl_stream_wait(self.stream)))
            };
        }
        for memory in memories {
            // SAFETY: created above, used by no pending execution (the stream was waited on).
            unsafe { ffi::dnnl_memory_destroy(memory) };
        }
        result
    }
}

impl Drop for Matmul {
    fn drop(&mut self) {
        // SAFETY: each handle was created by `new` (or is null) and is destroyed once, the
        // primitive before its descriptor, the stream before its engine.
        unsafe {
            if !self.primitive.is_null() {
                ffi::dnnl_primitive_destroy(self.primitive);
            }
            if !self.primitive_desc.is_null() {
                ffi::dnnl_primitive_desc_destroy(self.primitive_desc);
            }
            if !self.stream.is_null() {
                ffi::dnnl_stream_destroy(self.stream);
            }
            if !self.engine.is_null() {
                ffi::dnnl_engine_destroy(self.engine);
            }
        }
    }
}
