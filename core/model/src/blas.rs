//! f32 products of the Linear layers through a system BLAS loaded at run time (any library
//! with `cblas_sgemm`: OpenBLAS, BLIS, oneMKL), when the user asks for one (`EVRECON_BLAS`);
//! gemm otherwise.
//!
//! Why opt-in: on this project's 2-core AMD EPYC (AVX2), VGGT-1B's Linear shapes at 2 x 518
//! run at the same speed through gemm, Debian's OpenBLAS 0.3.21 and PyTorch's oneMKL on two
//! threads (within 5 %, BENCHMARKS.md); on one thread OpenBLAS is 5-30 % faster. A library
//! found on the machine would change the bits of every VGGT-1B run for no measured gain, so
//! it is not picked up unasked. oneMKL from PyPI, called directly, is no faster than gemm on
//! that CPU. The library is opened with `dlopen` (through `libloading`), not linked: evrecon
//! builds and runs without it, and the tests run both paths where it is installed.
//!
//! The library runs single-threaded; the rows of a product are split in fixed blocks over
//! rayon's threads (one `cblas_sgemm` call a block), so `--threads` holds, no second thread
//! pool spins beside rayon's, and the bits do not depend on the thread count.

use std::ffi::OsStr;
use std::path::PathBuf;
use std::sync::OnceLock;

/// `cblas_sgemm` (LP64: 32-bit integers, as Debian's OpenBLAS and oneMKL's default interface).
type Sgemm = unsafe extern "C" fn(
    layout: i32,
    trans_a: i32,
    trans_b: i32,
    m: i32,
    n: i32,
    k: i32,
    alpha: f32,
    a: *const f32,
    lda: i32,
    b: *const f32,
    ldb: i32,
    beta: f32,
    c: *mut f32,
    ldc: i32,
);

const CBLAS_ROW_MAJOR: i32 = 101;
const CBLAS_NO_TRANS: i32 = 111;
const CBLAS_TRANS: i32 = 112;

/// Libraries tried, in order, for `EVRECON_BLAS=auto`: Debian's `libopenblas0` (any variant).
pub const AUTO_LIBRARIES: &[&str] = &["libopenblas.so.0"];

/// The environment variable that chooses the BLAS ([`BlasChoice::from_env`]).
pub const BLAS_ENV: &str = "EVRECON_BLAS";

/// Products below this many multiply-adds (64 M) stay on gemm: the gain is in VGGT-1B's
/// layers (2,748 x 1,024 x 1,024 and up at 2 x 518), and the shipped small models (width 96,
/// at most 47 M in a 24-frame chunk) keep the bits they were measured with on every machine.
const MIN_WORK: usize = 1 << 26;

/// Rows of one library call when a product is split over threads. Fixed, not one block per
/// thread: a library's edge kernels sum in another order, so blocks that depended on the
/// thread count would make the bits depend on it. On one thread, 256-row blocks measured
/// 5-14 % slower than one call over all 2,748 rows of VGGT-1B at 2 x 518 (64-row blocks 15-30 %,
/// 512 level with 256), the price of bits that do not depend on the thread count.
const ROW_BLOCK: usize = 256;

/// Which BLAS the Linear layers use.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub enum BlasChoice {
    /// gemm (the default).
    #[default]
    Off,
    /// The first of [`AUTO_LIBRARIES`] that loads, else gemm.
    Auto,
    /// This library (a path or a name `dlopen` finds); failing to load it is an error.
    Library(PathBuf),
}

impl BlasChoice {
    /// `EVRECON_BLAS`: unset, empty, `none` or `gemm` -> [`BlasChoice::Off`]; `auto` ->
    /// [`BlasChoice::Auto`]; anything else is the library to load.
    pub fn from_env() -> BlasChoice {
        match std::env::var_os(BLAS_ENV) {
            None => BlasChoice::Off,
            Some(v) if v.is_empty() || v == "none" || v == "gemm" => BlasChoice::Off,
            Some(v) if v == "auto" => BlasChoice::Auto,
            Some(v) => BlasChoice::Library(PathBuf::from(v)),
        }
    }
}

/// A loaded BLAS library.
pub struct Blas {
    name: String,
    sgemm: Sgemm,
    // Keeps `sgemm` valid.
    _library: libloading::Library,
}

impl std::fmt::Debug for Blas {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Blas").field("name", &self.name).finish()
    }
}

impl Blas {
    /// Loads `library` (a path, or a file name the dynamic loader finds) and sets it to one
    /// thread. The error says what is missing.
    pub fn open(library: &OsStr) -> Result<Blas, String> {
        let shown = library.to_string_lossy().into_owned();
        // SAFETY: loading a shared library runs its initialisers; a BLAS's only set up its
        // thread pool and CPU dispatch.
        let lib = unsafe { libloading::Library::new(library) }.map_err(|e| format!("cannot load {shown}: {e}"))?;
        // SAFETY: the symbol is declared with cblas_sgemm's C signature (CBLAS, LP64).
        let sgemm = unsafe { lib.get::<Sgemm>(b"cblas_sgemm\0") }.map(|s| *s).map_err(|_| format!("{shown} has no cblas_sgemm: not a CBLAS library"))?;
        for setter in [&b"openblas_set_num_threads\0"[..], b"MKL_Set_Num_Threads\0"] {
            // SAFETY: both setters take one C int.
            if let Ok(set) = unsafe { lib.get::<unsafe extern "C" fn(i32)>(setter) } {
                // SAFETY: the symbol was resolved from the library kept alive in the result.
                unsafe { set(1) };
            }
        }
        Ok(Blas { name: shown, sgemm, _library: lib })
    }

    /// The library's name as it was given.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// `out[m x n] = a[m x k] b[n x k]^T (+ out, where accumulate)`, all row-major and dense
    /// (`dims` = (m, n, k)); the rows split in blocks of [`ROW_BLOCK`] over rayon's threads.
    pub fn matmul_transposed(&self, a: &[f32], b: &[f32], dims: (usize, usize, usize), out: &mut [f32], accumulate: bool) {
        use rayon::prelude::*;
        let (m, n, k) = dims;
        assert!(a.len() == m * k && b.len() == n * k && out.len() == m * n, "blas: operand sizes do not match {m} x {k} x {n}");
        assert!(m.max(n).max(k) <= i32::MAX as usize, "blas: dimensions beyond 32-bit CBLAS");
        if m == 0 || n == 0 {
            return;
        }
        let beta = if accumulate { 1.0 } else { 0.0 };
        let run = |rows: usize, a: &[f32], c: &mut [f32]| {
            // SAFETY: the slices hold rows x k, n x k and rows x n floats (asserted above), the
            // leading dimensions are the dense row lengths, and `c` is not aliased.
            unsafe {
                (self.sgemm)(
                    CBLAS_ROW_MAJOR,
                    CBLAS_NO_TRANS,
                    CBLAS_TRANS,
                    rows as i32,
                    n as i32,
                    k as i32,
                    1.0,
                    a.as_ptr(),
                    k as i32,
                    b.as_ptr(),
                    k as i32,
                    beta,
                    c.as_mut_ptr(),
                    n as i32,
                )
            }
        };
        if m <= ROW_BLOCK {
            run(m, a, out);
            return;
        }
        out.par_chunks_mut(ROW_BLOCK * n).zip(a.par_chunks(ROW_BLOCK * k)).for_each(|(c, a)| run(c.len() / n, a, c));
    }
}

static ACTIVE: OnceLock<Option<Blas>> = OnceLock::new();

fn load(choice: &BlasChoice) -> Result<Option<Blas>, String> {
    match choice {
        BlasChoice::Off => Ok(None),
        BlasChoice::Library(path) => Blas::open(path.as_os_str()).map(Some),
        BlasChoice::Auto => Ok(AUTO_LIBRARIES.iter().find_map(|name| Blas::open(OsStr::new(name)).ok())),
    }
}

/// Chooses the BLAS for the rest of the process (the first call decides; later ones and
/// [`active`] return that choice). Returns the library's name, `None` for gemm; the error
/// names `EVRECON_BLAS` and the library that did not load.
pub fn init(choice: &BlasChoice) -> Result<Option<&'static str>, String> {
    if let Some(done) = ACTIVE.get() {
        return Ok(done.as_ref().map(Blas::name));
    }
    let loaded = load(choice).map_err(|e| format!("{BLAS_ENV}: {e} (set it to a CBLAS library such as libopenblas.so.0, or to `none` for gemm)"))?;
    Ok(ACTIVE.get_or_init(|| loaded).as_ref().map(Blas::name))
}

/// The BLAS in use: the one [`init`] chose, else [`BlasChoice::from_env`]'s (a library that
/// does not load then means gemm); `None` means gemm.
pub fn active() -> Option<&'static Blas> {
    ACTIVE.get_or_init(|| load(&BlasChoice::from_env()).ok().flatten()).as_ref()
}

/// Whether a product of `m x k x n` goes through the BLAS when one is loaded.
pub fn worth_it(m: usize, n: usize, k: usize) -> bool {
    m.saturating_mul(n).saturating_mul(k) >= MIN_WORK
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: &[f32], b: &[f32], m: usize, n: usize, k: usize) -> Vec<f64> {
        (0..m * n).map(|i| (0..k).map(|p| a[(i / n) * k + p] as f64 * b[(i % n) * k + p] as f64).sum()).collect()
    }

    #[test]
    fn a_library_that_is_not_there_is_named() {
        let err = Blas::open(OsStr::new("/nonexistent/libnoblas.so")).unwrap_err();
        assert!(err.contains("/nonexistent/libnoblas.so"), "{err}");
        let err = init(&BlasChoice::Library("/nonexistent/libnoblas.so".into()));
        // Either this call decided (and failed, naming the variable), or an earlier one did.
        if let Err(e) = err {
            assert!(e.contains(BLAS_ENV) && e.contains("libnoblas"), "{e}");
        }
    }

    #[test]
    fn a_library_without_sgemm_is_refused() {
        let err = Blas::open(OsStr::new("libc.so.6")).unwrap_err();
        assert!(err.contains("no cblas_sgemm"), "{err}");
    }

    /// Runs where Debian's OpenBLAS is installed (CI installs it); says so where it is not.
    #[test]
    fn openblas_products_match_f64_on_every_split() {
        let Ok(blas) = Blas::open(OsStr::new("libopenblas.so.0")) else {
            eprintln!("libopenblas.so.0 not installed: the BLAS path is not tested here (apt-get install libopenblas0)");
            return;
        };
        // Three row blocks, the last a short one.
        let (m, n, k) = (600, 33, 129);
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 37 % 101) as f32 - 50.0) / 25.0).collect();
        let b: Vec<f32> = (0..n * k).map(|i| ((i * 53 % 97) as f32 - 48.0) / 24.0).collect();
        let want = naive(&a, &b, m, n, k);
        let mut first: Option<Vec<f32>> = None;
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let mut out = vec![1.0f32; m * n];
            pool.install(|| blas.matmul_transposed(&a, &b, (m, n, k), &mut out, true));
            let err = out.iter().zip(&want).map(|(o, w)| (*o as f64 - 1.0 - w).abs()).fold(0.0, f64::max);
            assert!(err < 1e-4, "{threads} threads: max error {err}");
            match &first {
                None => first = Some(out),
                Some(f) => assert!(f == &out, "{threads} threads give other bits than 1"),
            }
        }
    }
}
