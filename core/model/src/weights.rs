//! Loading checkpoints: safetensors (memory-mapped, tensors read on demand) or PyTorch `.pt`
//! state dicts with the reference key names, plus PEFT-style LoRA adapters.
//!
//! Construction walks the architecture through a `VarBuilder` whose backend records every
//! key it is asked for; missing or mis-shaped keys do not stop construction, so one error can
//! list all of them, together with the keys the checkpoint has but the network never read.

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Mutex, PoisonError};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::VarBuilder;
use candle_nn::var_builder::SimpleBackend;
use evrecon_core::file_error::FileError;

/// What went wrong loading a model.
#[derive(Debug, thiserror::Error)]
pub enum WeightError {
    /// A file could not be read or parsed.
    #[error("{path}: {why}")]
    File {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        why: String,
    },
    /// The checkpoint does not match the architecture.
    #[error("{path}: the weights do not match the model config:\n{}", problems.join("\n"))]
    Mismatch {
        /// The weights file.
        path: PathBuf,
        /// One line per missing, unexpected or mis-shaped key.
        problems: Vec<String>,
    },
    /// candle failed while building.
    #[error("building the network: {0}")]
    Candle(#[from] candle_core::Error),
}

impl WeightError {
    /// Whether the user can fix it (exit code 2): weights and configs are files they bring,
    /// and candle fails while building the network from them when they do not fit.
    pub fn is_user_error(&self) -> bool {
        true
    }
}

enum Source {
    Safetensors(candle_core::safetensors::MmapedSafetensors),
    Pth(candle_core::pickle::PthTensors),
    Memory(HashMap<String, Tensor>),
    /// Random N(0, std^2) weights of whatever shape is asked for (benchmarks).
    Random(f64),
}

/// A LoRA adapter for one Linear: `W + scale * B A`.
#[derive(Clone, Debug)]
pub struct LoraPair {
    /// `lora_A` [r, in].
    pub a: Tensor,
    /// `lora_B` [out, r].
    pub b: Tensor,
    /// alpha / r.
    pub scale: f64,
}

/// A PEFT adapter: per target Linear (key of its weight), its A/B pair.
#[derive(Clone, Debug, Default)]
pub struct LoraAdapter {
    /// Keyed by the base weight's key, e.g. `aggregator.frame_blocks.0.attn.qkv.weight`.
    pub pairs: HashMap<String, LoraPair>,
    /// Rank.
    pub r: usize,
    /// Alpha.
    pub alpha: f64,
}

impl LoraAdapter {
    /// Reads `adapter_model.safetensors` (+ `adapter_config.json` beside it; without one,
    /// r = 16 and alpha = 32 as in the paper). Every option of PEFT's LoRA config that changes
    /// the arithmetic is honoured: `r`, `lora_alpha`, `use_rslora` (scale alpha / sqrt(r)),
    /// `rank_pattern` / `alpha_pattern` (per-module r and alpha, keys matched as PEFT matches
    /// them) and `fan_in_fan_out` (which PEFT itself turns off for `nn.Linear`, the only layers
    /// adapted here). Options this loader does not implement (`use_dora`, `lora_bias`,
    /// `layer_replication`, another `peft_type`) are refused, never silently ignored.
    pub fn load(path: &Path, device: &Device) -> Result<Self, WeightError> {
        let err = |why: String| WeightError::File { path: path.to_path_buf(), why };
        let cfg_path = path.with_file_name("adapter_config.json");
        let config = match std::fs::read_to_string(&cfg_path) {
            Ok(text) => PeftLoraConfig::parse(&text).map_err(|why| WeightError::File { path: cfg_path.clone(), why })?,
            Err(_) => PeftLoraConfig::default(),
        };
        let (r, alpha) = (config.r, config.alpha);
        let tensors = candle_core::safetensors::load(path, device).map_err(|e| err(format!("not a readable safetensors file: {e}")))?;
        let mut a_of = HashMap::new();
        let mut b_of = HashMap::new();
        for (k, t) in tensors {
            let k = k.strip_prefix("base_model.model.").unwrap_or(&k).to_string();
            if let Some(m) = k.strip_suffix(".lora_A.weight").or_else(|| k.strip_suffix(".lora_A.default.weight")) {
                a_of.insert(m.to_string(), t);
            } else if let Some(m) = k.strip_suffix(".lora_B.weight").or_else(|| k.strip_suffix(".lora_B.default.weight")) {
                b_of.insert(m.to_string(), t);
            } else {
                return Err(err(format!("unexpected key {k:?} in a LoRA adapter (expected *.lora_A.weight / *.lora_B.weight)")));
            }
        }
        let mut pairs = HashMap::new();
        for (m, a) in a_of {
            let b = b_of.remove(&m).ok_or_else(|| err(format!("{m}: lora_A without lora_B")))?;
            let (ra, _) = a.dims2().map_err(|e| err(format!("{m}.lora_A: {e}")))?;
            let (_, rb) = b.dims2().map_err(|e| err(format!("{m}.lora_B: {e}")))?;
            let (rank, scale) = config.rank_and_scale(&m).map_err(|why| WeightError::File { path: cfg_path.clone(), why })?;
            if ra != rank || rb != rank {
                return Err(err(format!("{m}: rank {ra}/{rb} does not match r = {rank} of the adapter config")));
            }
            pairs.insert(format!("{m}.weight"), LoraPair { a, b, scale });
        }
        if let Some(m) = b_of.keys().next() {
            return Err(err(format!("{m}: lora_B without lora_A")));
        }
        Ok(LoraAdapter { pairs, r, alpha })
    }
}

/// The parts of PEFT's `adapter_config.json` (LoRA) that decide the arithmetic.
#[derive(Debug)]
struct PeftLoraConfig {
    r: usize,
    alpha: f64,
    use_rslora: bool,
    /// `(pattern, r)` and `(pattern, alpha)`; a module two patterns give different values is
    /// refused (PEFT takes the first in the file's order, which a JSON object does not keep).
    rank_pattern: Vec<(regex::Regex, usize)>,
    alpha_pattern: Vec<(regex::Regex, f64)>,
}

impl Default for PeftLoraConfig {
    fn default() -> Self {
        PeftLoraConfig { r: 16, alpha: 32.0, use_rslora: false, rank_pattern: Vec::new(), alpha_pattern: Vec::new() }
    }
}

impl PeftLoraConfig {
    fn parse(text: &str) -> Result<Self, String> {
        let v: serde_json::Value = serde_json::from_str(text).map_err(|e| format!("not valid JSON: {e}"))?;
        let mut c = PeftLoraConfig::default();
        if let Some(t) = v.get("peft_type").and_then(|t| t.as_str()).filter(|t| !t.eq_ignore_ascii_case("LORA")) {
            return Err(format!("peft_type {t:?}: only LoRA adapters are supported"));
        }
        for (key, what) in [("use_dora", "DoRA (use_dora)"), ("lora_bias", "LoRA biases (lora_bias)")] {
            if v.get(key).and_then(|x| x.as_bool()) == Some(true) {
                return Err(format!("{what} is not supported; merge the adapter with peft (merge_and_unload) and pass the merged weights"));
            }
        }
        if v.get("layer_replication").is_some_and(|x| !x.is_null()) {
            return Err("layer_replication is not supported; merge the adapter with peft (merge_and_unload) and pass the merged weights".into());
        }
        let positive = |key: &str, x: &serde_json::Value| -> Result<f64, String> {
            x.as_f64().filter(|v| *v > 0.0 && v.is_finite()).ok_or_else(|| format!("{key} = {x}: must be a positive number"))
        };
        if let Some(x) = v.get("r") {
            c.r = positive("r", x)? as usize;
        }
        if let Some(x) = v.get("lora_alpha") {
            c.alpha = positive("lora_alpha", x)?;
        }
        c.use_rslora = v.get("use_rslora").and_then(|x| x.as_bool()).unwrap_or(false);
        // PEFT matches a pattern against a module's full name as `(.*\.)?(pattern)$`.
        let pattern =
            |key: &str| -> Result<regex::Regex, String> { regex::Regex::new(&format!(r"^(.*\.)?(?:{key})$")).map_err(|e| format!("pattern {key:?}: {e}")) };
        for (table, what) in [("rank_pattern", true), ("alpha_pattern", false)] {
            let Some(map) = v.get(table).and_then(|x| x.as_object()) else { continue };
            for (key, x) in map {
                let value = positive(&format!("{table}[{key:?}]"), x)?;
                if what {
                    c.rank_pattern.push((pattern(key)?, value as usize));
                } else {
                    c.alpha_pattern.push((pattern(key)?, value));
                }
            }
        }
        Ok(c)
    }

    /// The rank and the scale (alpha / r, or alpha / sqrt(r) with rsLoRA) of one module.
    fn rank_and_scale(&self, module: &str) -> Result<(usize, f64), String> {
        fn pick<T: Copy + PartialEq + std::fmt::Display>(table: &str, patterns: &[(regex::Regex, T)], module: &str, default: T) -> Result<T, String> {
            let mut hits = patterns.iter().filter(|(p, _)| p.is_match(module));
            let Some((first, value)) = hits.next() else { return Ok(default) };
            match hits.find(|(_, v)| v != value) {
                Some((other, v)) => Err(format!("{table}: {module} matches {:?} ({value}) and {:?} ({v})", first.as_str(), other.as_str())),
                None => Ok(*value),
            }
        }
        let r = pick("rank_pattern", &self.rank_pattern, module, self.r)?;
        let alpha = pick("alpha_pattern", &self.alpha_pattern, module, self.alpha)?;
        Ok((r, if self.use_rslora { alpha / (r as f64).sqrt() } else { alpha / r as f64 }))
    }
}

/// How a LoRA adapter is applied.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum LoraMode {
    /// Merge `W + (alpha/r) B A` into the weights at load time (inference).
    #[default]
    Merge,
    /// Keep A and B beside W (training, or switching adapters).
    Separate,
}

/// A stand-in for a missing tensor so construction can go on and report every problem: a
/// broadcast scalar, so a wrong config does not allocate gigabytes of zeros.
fn placeholder(s: Shape, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
    Tensor::zeros((), dtype, dev)?.broadcast_as(s)
}

/// Problems listed in full before the rest is summarised.
const MAX_LISTED: usize = 30;

struct RecordingBackend {
    source: Source,
    /// What the stored keys carry before the network's names (DDP's `module.`), or "".
    stored_prefix: String,
    path: PathBuf,
    shapes: HashMap<String, Vec<usize>>,
    used: Mutex<BTreeSet<String>>,
    problems: Mutex<Vec<String>>,
    lora: Option<LoraAdapter>,
    lora_mode: LoraMode,
}

impl RecordingBackend {
    fn load_raw(&self, name: &str, dev: &Device) -> candle_core::Result<Tensor> {
        let stored;
        let name = if self.stored_prefix.is_empty() {
            name
        } else {
            stored = format!("{}{name}", self.stored_prefix);
            stored.as_str()
        };
        match &self.source {
            Source::Safetensors(st) => st.load(name, dev),
            Source::Pth(p) => p.get(name)?.ok_or_else(|| candle_core::Error::Msg(format!("no tensor {name}"))),
            Source::Memory(m) => m.get(name).cloned().ok_or_else(|| candle_core::Error::Msg(format!("no tensor {name}"))),
            Source::Random(_) => Err(candle_core::Error::Msg(format!("random weights have no stored {name}"))),
        }
    }
}

/// One random weight: N(0, std^2), but a LayerNorm's weight 1 and bias 0 and a LayerScale's
/// gamma 0.1 (PyTorch's and the proxy's initialisation). With every weight at std 0.02 the
/// norms shrank the activations 50-fold, so a benchmark ran each block on activations far
/// smaller than a trained network's (and than the proxy's, beside which it is timed).
fn random_weight(name: &str, shape: Shape, std: f64, dev: &Device) -> candle_core::Result<Tensor> {
    let (parent, leaf) = name.rsplit_once('.').unwrap_or(("", name));
    let module = parent.rsplit('.').next().unwrap_or(parent);
    let is_norm = module.contains("norm") && shape.rank() == 1;
    match leaf {
        "weight" if is_norm => Tensor::ones(shape, DType::F32, dev),
        "bias" if is_norm => Tensor::zeros(shape, DType::F32, dev),
        "gamma" if module.starts_with("ls") => Tensor::full(0.1f32, shape, dev),
        _ => Tensor::randn(0f32, std as f32, shape, dev),
    }
}

impl SimpleBackend for RecordingBackend {
    fn get(&self, s: Shape, name: &str, _h: candle_nn::Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.used.lock().unwrap_or_else(PoisonError::into_inner).insert(name.to_string());
        if let Source::Random(std) = self.source {
            return random_weight(name, s, std, dev)?.to_dtype(dtype);
        }
        let Some(have) = self.shapes.get(name) else {
            self.problems.lock().unwrap_or_else(PoisonError::into_inner).push(format!("  missing: {name} (expected shape {:?})", s.dims()));
            return placeholder(s, dtype, dev);
        };
        if have.as_slice() != s.dims() {
            self.problems
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .push(format!("  wrong shape: {name} is {have:?}, the config needs {:?}", s.dims()));
            return placeholder(s, dtype, dev);
        }
        let mut t = self.load_raw(name, dev)?.to_dtype(DType::F32)?;
        if self.lora_mode == LoraMode::Merge
            && let Some(pair) = self.lora.as_ref().and_then(|l| l.pairs.get(name))
        {
            let delta = pair.b.to_dtype(DType::F32)?.matmul(&pair.a.to_dtype(DType::F32)?)?;
            if delta.dims() != t.dims() {
                self.problems.lock().unwrap_or_else(PoisonError::into_inner).push(format!(
                    "  LoRA {name}: B A is {:?}, the weight is {:?}",
                    delta.dims(),
                    t.dims()
                ));
            } else {
                t = (t + (delta * pair.scale)?)?;
            }
        }
        t.to_dtype(dtype)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.used.lock().unwrap_or_else(PoisonError::into_inner).insert(name.to_string());
        self.load_raw(name, dev)?.to_dtype(dtype)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.shapes.contains_key(name)
    }
}

/// A checkpoint opened for building a network.
pub struct Checkpoint {
    backend: SharedBackend,
    path: PathBuf,
    unwrapped: Option<String>,
}

/// Shares the recording backend between the VarBuilder and the final check.
#[derive(Clone)]
struct SharedBackend(std::sync::Arc<RecordingBackend>);

impl SimpleBackend for SharedBackend {
    fn get(&self, s: Shape, name: &str, h: candle_nn::Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.0.get(s, name, h, dtype, dev)
    }
    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.0.get_unchecked(name, dtype, dev)
    }
    fn contains_tensor(&self, name: &str) -> bool {
        self.0.contains_tensor(name)
    }
}

/// Checks every string length in a `.pt` file's pickles against the bytes that follow it.
/// candle's pickle reader (0.11) allocates a `BINUNICODE` string's length as read from the
/// file before reading it: a crafted 1 KB file asked for 2.6 GB (found by fuzzing). This walks
/// the opcodes candle knows, with their argument sizes; at one it does not know it stops, and
/// candle reports the file.
fn check_pickle_lengths(path: &Path) -> Result<(), String> {
    use std::io::Read;
    let file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file)).map_err(|e| format!("not a zip archive: {e}"))?;
    for i in 0..zip.len() {
        let mut member = zip.by_index(i).map_err(|e| e.to_string())?;
        if !member.name().ends_with("data.pkl") {
            continue;
        }
        let mut pickle = Vec::new();
        // A state dict's pickle holds names and shapes, not data: megabytes at most.
        member.by_ref().take(1 << 28).read_to_end(&mut pickle).map_err(|e| format!("{}: {e}", member.name()))?;
        let mut at = 0usize;
        let arg = |at: usize, n: usize| pickle.get(at + 1..at + 1 + n);
        while let Some(&op) = pickle.get(at) {
            let skip = match op {
                b'.' => break,
                0x80 | b'q' | b'K' | b'h' => 1,
                b'M' => 2,
                b'r' | b'J' | b'j' => 4,
                b'G' => 8,
                b')' | b'R' | b'(' | b't' | b'Q' | 0x85..=0x89 | b'N' | b's' | b'u' | b'}' | b'd' | b'b' | 0x81 | b']' | b'a' | b'e' => 0,
                b'c' => {
                    // Two newline-terminated names.
                    let rest = &pickle[at + 1..];
                    let first = rest.iter().position(|&b| b == b'\n').map_or(rest.len(), |p| p + 1);
                    first + rest[first..].iter().position(|&b| b == b'\n').map_or(rest.len() - first, |p| p + 1)
                }
                b'X' => {
                    let len = arg(at, 4).map_or(0, |b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize);
                    if len > pickle.len().saturating_sub(at + 5) {
                        return Err(format!("{}: a string at byte {at} claims {len} bytes, more than the pickle holds", member.name()));
                    }
                    4 + len
                }
                0x8a => 1 + arg(at, 1).map_or(0, |b| b[0] as usize),
                _ => break,
            };
            at += 1 + skip;
        }
    }
    Ok(())
}

/// Keys of `torch.save({...})` dicts that training code puts its state dict under.
const WRAPPER_KEYS: [&str; 4] = ["model", "state_dict", "model_state_dict", "module"];

/// What `torch.nn.parallel.DistributedDataParallel` puts before every key.
const DDP_PREFIX: &str = "module.";

/// Key prefixes a checkpoint may carry that this network does not use (the track head,
/// which needs query points and is not ported) and keys unused at inference.
const IGNORED: &[&str] = &["track_head.", "aggregator.patch_embed.mask_token"];

impl Checkpoint {
    /// Opens `weights.safetensors` (mmap) or a PyTorch `.pt`/`.pth` state dict. A checkpoint
    /// as training code saves it is unwrapped: the state dict under `model`, `state_dict`,
    /// `model_state_dict` or `module` of `torch.save({...})`, and keys without DDP's
    /// `module.` prefix ([`Self::unwrapped`] says what was taken).
    pub fn open(path: &Path) -> Result<Self, WeightError> {
        let err = |why: String| WeightError::File { path: path.to_path_buf(), why };
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        let mut taken = Vec::new();
        let (source, mut shapes): (Source, HashMap<String, Vec<usize>>) = if ext == "pt" || ext == "pth" || ext == "bin" {
            check_pickle_lengths(path).map_err(|why| err(format!("not a readable PyTorch state dict: {why}")))?;
            let open = |key: Option<&str>| candle_core::pickle::PthTensors::new(path, key);
            let mut p = open(None).map_err(|e| err(format!("not a readable PyTorch state dict: {e}")))?;
            // A dict of a state dict and training state holds no tensors at its top level.
            if p.tensor_infos().is_empty()
                && let Some((key, q)) = WRAPPER_KEYS.iter().find_map(|k| open(Some(k)).ok().filter(|q| !q.tensor_infos().is_empty()).map(|q| (k, q)))
            {
                taken.push(format!("the state dict under `{key}`"));
                p = q;
            }
            let shapes = p.tensor_infos().iter().map(|(k, i)| (k.clone(), i.layout.shape().dims().to_vec())).collect();
            (Source::Pth(p), shapes)
        } else {
            // SAFETY: the file is opened read-only; like every mmap reader we
            // assume nobody truncates it while the model loads.
            let st = unsafe { candle_core::safetensors::MmapedSafetensors::new(path) }
                .map_err(|e| err(format!("not a readable safetensors file (truncated or corrupt?): {e}")))?;
            let shapes = st.tensors().into_iter().map(|(k, v)| (k, v.shape().to_vec())).collect();
            (Source::Safetensors(st), shapes)
        };
        let mut stored_prefix = String::new();
        if !shapes.is_empty() && shapes.keys().all(|k| k.starts_with(DDP_PREFIX)) {
            stored_prefix = DDP_PREFIX.to_string();
            shapes = shapes.into_iter().map(|(k, v)| (k[DDP_PREFIX.len()..].to_string(), v)).collect();
            taken.push(format!("keys without DDP's `{DDP_PREFIX}` prefix"));
        }
        let mut ckpt = Self::from_source(source, shapes, path);
        std::sync::Arc::get_mut(&mut ckpt.backend.0).expect("a fresh checkpoint is not shared").stored_prefix = stored_prefix;
        ckpt.unwrapped = (!taken.is_empty()).then(|| format!("a training checkpoint: took {}", taken.join(", ")));
        if let Some(note) = &ckpt.unwrapped {
            // A choice made for the user: say it where they look (the app shows warnings).
            tracing::warn!("{}: {note}", path.display());
        }
        Ok(ckpt)
    }

    /// What [`Self::open`] unwrapped from a training checkpoint (`None` for a plain state
    /// dict), for the user to see what was loaded.
    pub fn unwrapped(&self) -> Option<&str> {
        self.unwrapped.as_deref()
    }

    /// Wraps in-memory tensors (tests, random-weight benchmarks).
    pub fn from_tensors(tensors: HashMap<String, Tensor>, name: &str) -> Self {
        let shapes = tensors.iter().map(|(k, t)| (k.clone(), t.dims().to_vec())).collect();
        Self::from_source(Source::Memory(tensors), shapes, Path::new(name))
    }

    fn from_source(source: Source, shapes: HashMap<String, Vec<usize>>, path: &Path) -> Self {
        let backend = RecordingBackend {
            source,
            stored_prefix: String::new(),
            path: path.to_path_buf(),
            shapes,
            used: Mutex::new(BTreeSet::new()),
            problems: Mutex::new(Vec::new()),
            lora: None,
            lora_mode: LoraMode::Merge,
        };
        Checkpoint { backend: SharedBackend(std::sync::Arc::new(backend)), path: path.to_path_buf(), unwrapped: None }
    }

    /// Random weights of any architecture, for benchmarks: N(0, std^2), except the LayerNorms
    /// (weight 1, bias 0) and the LayerScales (0.1), as PyTorch's defaults and the PyTorch proxy
    /// (`shared/bench/torch_vggt_proxy.py`) initialise them ([`random_weight`]).
    pub fn random(std: f64) -> Self {
        Self::from_source(Source::Random(std), HashMap::new(), Path::new("<random weights>"))
    }

    /// Applies a LoRA adapter (before [`Checkpoint::var_builder`]).
    pub fn with_lora(mut self, adapter: LoraAdapter, mode: LoraMode) -> Self {
        let inner = std::sync::Arc::get_mut(&mut self.backend.0).expect("with_lora before var_builder");
        inner.lora = Some(adapter);
        inner.lora_mode = mode;
        self
    }

    /// The adapter pairs kept separate ([`LoraMode::Separate`]), for layers to pick up.
    pub fn separate_lora(&self) -> Option<&LoraAdapter> {
        (self.backend.0.lora_mode == LoraMode::Separate).then_some(()).and(self.backend.0.lora.as_ref())
    }

    /// Number of tensors and parameters in the file.
    pub fn size(&self) -> (usize, usize) {
        let s = &self.backend.0.shapes;
        (s.len(), s.values().map(|d| d.iter().product::<usize>()).sum())
    }

    /// The dtype of the stored weights (of the first tensor), for `model info`.
    pub fn stored_dtype(&self) -> Option<DType> {
        match &self.backend.0.source {
            Source::Safetensors(st) => st.tensors().first().and_then(|(_, v)| candle_core::DType::try_from(v.dtype()).ok()),
            Source::Pth(p) => p.tensor_infos().values().next().map(|i| i.dtype),
            Source::Memory(m) => m.values().next().map(|t| t.dtype()),
            Source::Random(_) => Some(DType::F32),
        }
    }

    /// A VarBuilder reading this checkpoint; starts a new record of keys read, which
    /// [`Checkpoint::finish`] checks.
    pub fn var_builder(&self, dtype: DType, device: &Device) -> VarBuilder<'static> {
        self.backend.0.used.lock().unwrap_or_else(PoisonError::into_inner).clear();
        self.backend.0.problems.lock().unwrap_or_else(PoisonError::into_inner).clear();
        VarBuilder::from_backend(Box::new(self.backend.clone()), dtype, device.clone())
    }

    /// After construction: one error listing every missing, mis-shaped and unexpected key.
    pub fn finish(&self) -> Result<(), WeightError> {
        let b = &self.backend.0;
        let mut problems = b.problems.lock().unwrap_or_else(PoisonError::into_inner).clone();
        let used = b.used.lock().unwrap_or_else(PoisonError::into_inner);
        let mut unexpected: Vec<&String> = b.shapes.keys().filter(|k| !used.contains(*k) && !IGNORED.iter().any(|p| k.starts_with(p))).collect();
        unexpected.sort();
        for k in unexpected {
            problems.push(format!("  unexpected: {k} {:?} (not part of this architecture)", b.shapes[k]));
        }
        if let Some(l) = &b.lora {
            let mut stray: Vec<&String> = l.pairs.keys().filter(|k| !used.contains(*k)).collect();
            stray.sort();
            for k in stray {
                problems.push(format!("  LoRA target {k} is not a weight of this network"));
            }
        }
        if problems.is_empty() {
            return Ok(());
        }
        problems.sort();
        let total = problems.len();
        let missing = problems.iter().filter(|p| p.starts_with("  missing")).count();
        if total > MAX_LISTED {
            problems.truncate(MAX_LISTED);
            problems.push(format!("  ... and {} more ({total} problems in all)", total - MAX_LISTED));
        }
        if missing * 2 > used.len() {
            problems.push(format!("  most keys are missing ({missing} of {}): is this checkpoint for another architecture? pass its config.json", used.len()));
        }
        Err(WeightError::Mismatch { path: b.path.clone(), problems })
    }

    /// The weights file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Saves named tensors as safetensors (candle's writer: entries in a fixed order, so the
/// same tensors give the same bytes), atomically like [`evrecon_core::tensor_file::write_atomic`].
pub fn write_safetensors_atomic(path: &Path, tensors: &std::collections::HashMap<String, candle_core::Tensor>) -> Result<(), FileError> {
    evrecon_core::atomic::create_with(path, |tmp| candle_core::safetensors::save(tensors, tmp)).map_err(|e| FileError::output(path, e))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    /// The random weights' norms and LayerScales start as PyTorch's do; every other weight is
    /// N(0, std^2).
    #[test]
    fn random_weights_start_norms_and_layer_scales_as_pytorch_does() {
        let dev = Device::Cpu;
        let values = |name: &str, n: usize| random_weight(name, Shape::from(n), 0.02, &dev).unwrap().to_vec1::<f32>().unwrap();
        for name in ["aggregator.frame_blocks.3.norm1.weight", "aggregator.frame_blocks.3.attn.q_norm.weight", "camera_head.trunk_norm.weight"] {
            assert!(values(name, 64).iter().all(|v| *v == 1.0), "{name}");
        }
        assert!(values("aggregator.patch_embed.norm.bias", 64).iter().all(|v| *v == 0.0));
        assert!(values("aggregator.global_blocks.0.ls2.gamma", 64).iter().all(|v| *v == 0.1));
        let w = values("aggregator.frame_blocks.0.mlp.fc1.weight", 100_000);
        let std = (w.iter().map(|v| (*v as f64).powi(2)).sum::<f64>() / w.len() as f64).sqrt();
        assert!((std - 0.02).abs() < 0.001, "fc1 std {std}");
        let conv = random_weight("depth_head.norm.weight", Shape::from((4, 4)), 0.02, &dev).unwrap();
        assert!(conv.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().any(|v| *v != 1.0), "a 2-D weight is not a norm's");
    }
}
