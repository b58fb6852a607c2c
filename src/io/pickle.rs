//! A small pickle machine for the files `torch.save` writes.
//!
//! It runs the opcodes a state dict (or a training checkpoint holding one) uses and builds a tree of
//! plain values in an arena; nothing in the file is ever called. The classes that matter to a state
//! dict (`OrderedDict`, the storage types, `torch._utils._rebuild_tensor_v2` and its kin) are
//! understood; any other class becomes an opaque object, which is an error only where a tensor or a
//! dict is needed (checkpoints also pickle their training arguments, paths and NumPy scalars, which
//! must not stop a load). Names that exist to run code (`os.system`, `subprocess.*`, `eval`, ...)
//! are refused where the file refers to them, so such a file fails with a message saying so.
//! Unknown opcodes, truncated input and malformed arguments are errors naming the
//! opcode, its byte offset and the file.
//!
//! Values live in one arena and refer to each other by index, so shared and mutated objects (the
//! memo) behave as in Python, and no input, however deeply nested or cyclic, can make dropping the
//! tree recurse.

use super::host_tensor::DType;
use crate::{Error, Result};
use std::collections::HashMap;

/// Index of a value in the arena.
pub type Id = usize;

/// The legacy storage class (`torch.FloatStorage`, ...) that torch.save names.
fn storage_class_dtype(name: &str) -> Option<DType> {
    Some(match name {
        "FloatStorage" => DType::F32,
        "HalfStorage" => DType::F16,
        "BFloat16Storage" => DType::BF16,
        "DoubleStorage" => DType::F64,
        "LongStorage" => DType::I64,
        "IntStorage" => DType::I32,
        "ShortStorage" => DType::I16,
        "CharStorage" => DType::I8,
        "ByteStorage" => DType::U8,
        "BoolStorage" => DType::Bool,
        _ => return None,
    })
}

/// A dtype object (`torch.float32`, `torch.half`, ...).
fn torch_attr_dtype(name: &str) -> Option<DType> {
    Some(match name {
        "float32" | "float" => DType::F32,
        "float16" | "half" => DType::F16,
        "bfloat16" => DType::BF16,
        "float64" | "double" => DType::F64,
        "int64" | "long" => DType::I64,
        "int32" | "int" => DType::I32,
        "int16" | "short" => DType::I16,
        "int8" => DType::I8,
        "uint8" => DType::U8,
        "bool" => DType::Bool,
        _ => return None,
    })
}

/// The classes and functions a state dict pickle refers to.
#[derive(Clone, Debug, PartialEq)]
pub enum Global {
    /// `collections.OrderedDict` or `collections.defaultdict`: built as a plain dict.
    Dict,
    /// `torch._utils._rebuild_tensor_v2` (and `_rebuild_tensor`).
    RebuildTensor,
    /// `torch._utils._rebuild_tensor_v3` (untyped storage, dtype as an argument).
    RebuildTensorV3,
    /// `torch._utils._rebuild_parameter` / `_rebuild_parameter_with_state`: the tensor itself.
    RebuildParameter,
    /// `torch._tensor._rebuild_from_type_v2(func, type, args, state)`: `func(*args)`.
    RebuildFromType,
    /// `torch.FloatStorage`, ... (the type of a persistent storage id).
    StorageType(DType),
    /// `torch.UntypedStorage`.
    UntypedStorage,
    /// `torch.float32`, ... (a dtype object).
    Dtype(DType),
    /// Any other class or function: kept by name, never called.
    Other(String),
}

impl Global {
    /// The Python name it stands for (`torch._utils._rebuild_tensor_v2`, `os.path.join`).
    pub fn python_name(&self) -> String {
        match self {
            Global::Dict => "collections.OrderedDict".into(),
            Global::RebuildTensor => "torch._utils._rebuild_tensor_v2".into(),
            Global::RebuildTensorV3 => "torch._utils._rebuild_tensor_v3".into(),
            Global::RebuildParameter => "torch._utils._rebuild_parameter".into(),
            Global::RebuildFromType => "torch._tensor._rebuild_from_type_v2".into(),
            Global::StorageType(d) => format!("the torch storage type of {}", d.torch_name()),
            Global::UntypedStorage => "torch.UntypedStorage".into(),
            Global::Dtype(d) => format!("torch.{}", d.torch_name()),
            Global::Other(name) => name.clone(),
        }
    }
}

/// Modules whose names exist to run code, spawn processes or reach the network: a checkpoint has
/// no reason to refer to them.
const REFUSED_MODULES: &[&str] = &[
    "os",
    "posix",
    "nt",
    "subprocess",
    "sys",
    "shutil",
    "socket",
    "importlib",
    "runpy",
    "pty",
    "code",
    "codeop",
    "ctypes",
    "marshal",
    "pickle",
    "_pickle",
    "webbrowser",
    "commands",
    "multiprocessing",
    "signal",
    "pdb",
    "timeit",
];
/// Builtins that run code or reach into objects.
const REFUSED_BUILTINS: &[&str] = &[
    "eval",
    "exec",
    "compile",
    "open",
    "__import__",
    "getattr",
    "setattr",
    "delattr",
    "input",
    "breakpoint",
    "globals",
    "locals",
    "vars",
];

/// "1 item", "3 items".
fn items(n: usize) -> String {
    if n == 1 { "1 item".into() } else { format!("{n} items") }
}

/// Whether a file may not refer to `module.name`.
fn refused_global(module: &str, name: &str) -> bool {
    let top = module.split('.').next().unwrap_or(module);
    REFUSED_MODULES.contains(&top)
        || (matches!(module, "builtins" | "__builtin__") && REFUSED_BUILTINS.contains(&name))
}

/// A tensor as the pickle describes it: a view into a storage.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorRef {
    /// Key of the storage (the file `data/<key>` in the archive).
    pub key: String,
    /// Element type of the storage.
    pub dtype: DType,
    /// Elements in the storage.
    pub storage_numel: u64,
    pub offset: u64,
    pub size: Vec<u64>,
    pub stride: Vec<u64>,
}

/// One value of the unpickled tree.
#[derive(Clone, Debug)]
pub enum Obj {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Id>),
    List(Vec<Id>),
    Dict(Vec<(Id, Id)>),
    Global(Global),
    /// A storage named by a persistent id: ('storage', type, key, location, numel).
    Storage {
        dtype: Option<DType>,
        key: String,
        numel: u64,
    },
    Tensor(TensorRef),
    /// An instance of a class this machine does not model; `state` is what BUILD gave it.
    Opaque {
        class: String,
        state: Option<Id>,
    },
}

/// The result of running a pickle: the arena and the root value.
pub struct Pickle {
    pub objs: Vec<Obj>,
    pub root: Id,
}

impl Pickle {
    pub fn get(&self, id: Id) -> &Obj {
        &self.objs[id]
    }

    /// The string a value holds, if it is one.
    pub fn as_str(&self, id: Id) -> Option<&str> {
        match &self.objs[id] {
            Obj::Str(s) => Some(s),
            _ => None,
        }
    }

    /// A short description of a value's type for error messages.
    pub fn type_name(&self, id: Id) -> String {
        match &self.objs[id] {
            Obj::None => "None".into(),
            Obj::Bool(_) => "bool".into(),
            Obj::Int(_) => "int".into(),
            Obj::Float(_) => "float".into(),
            Obj::Str(_) => "str".into(),
            Obj::Bytes(_) => "bytes".into(),
            Obj::Tuple(_) => "tuple".into(),
            Obj::List(_) => "list".into(),
            Obj::Dict(_) => "dict".into(),
            Obj::Global(g) => format!("global {}", g.python_name()),
            Obj::Storage { .. } => "storage".into(),
            Obj::Tensor(_) => "tensor".into(),
            Obj::Opaque { class, .. } => format!("object of class {class}"),
        }
    }
}

fn opcode_name(op: u8) -> &'static str {
    match op {
        b'(' => "MARK",
        b'.' => "STOP",
        b'0' => "POP",
        b'1' => "POP_MARK",
        b'2' => "DUP",
        b'F' => "FLOAT",
        b'I' => "INT",
        b'J' => "BININT",
        b'K' => "BININT1",
        b'L' => "LONG",
        b'M' => "BININT2",
        b'N' => "NONE",
        b'P' => "PERSID",
        b'Q' => "BINPERSID",
        b'R' => "REDUCE",
        b'S' => "STRING",
        b'T' => "BINSTRING",
        b'U' => "SHORT_BINSTRING",
        b'V' => "UNICODE",
        b'X' => "BINUNICODE",
        b'a' => "APPEND",
        b'b' => "BUILD",
        b'c' => "GLOBAL",
        b'd' => "DICT",
        b'}' => "EMPTY_DICT",
        b'e' => "APPENDS",
        b'g' => "GET",
        b'h' => "BINGET",
        b'i' => "INST",
        b'j' => "LONG_BINGET",
        b'l' => "LIST",
        b']' => "EMPTY_LIST",
        b'o' => "OBJ",
        b'p' => "PUT",
        b'q' => "BINPUT",
        b'r' => "LONG_BINPUT",
        b's' => "SETITEM",
        b't' => "TUPLE",
        b')' => "EMPTY_TUPLE",
        b'u' => "SETITEMS",
        b'G' => "BINFLOAT",
        0x80 => "PROTO",
        0x81 => "NEWOBJ",
        0x82 => "EXT1",
        0x83 => "EXT2",
        0x84 => "EXT4",
        0x85 => "TUPLE1",
        0x86 => "TUPLE2",
        0x87 => "TUPLE3",
        0x88 => "NEWTRUE",
        0x89 => "NEWFALSE",
        0x8a => "LONG1",
        0x8b => "LONG4",
        0x8c => "SHORT_BINUNICODE",
        0x8d => "BINUNICODE8",
        0x8e => "BINBYTES8",
        0x8f => "EMPTY_SET",
        0x90 => "ADDITEMS",
        0x91 => "FROZENSET",
        0x92 => "NEWOBJ_EX",
        0x93 => "STACK_GLOBAL",
        0x94 => "MEMOIZE",
        0x95 => "FRAME",
        0x96 => "BYTEARRAY8",
        0x97 => "NEXT_BUFFER",
        0x98 => "READONLY_BUFFER",
        b'B' => "BINBYTES",
        b'C' => "SHORT_BINBYTES",
        _ => "unknown",
    }
}

fn resolve_global(module: &str, name: &str) -> Global {
    match (module, name) {
        ("collections", "OrderedDict") | ("collections", "defaultdict") | ("builtins", "dict") => {
            Global::Dict
        }
        ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => Global::RebuildTensor,
        ("torch._utils", "_rebuild_tensor_v3") => Global::RebuildTensorV3,
        ("torch._utils", "_rebuild_parameter") | ("torch._utils", "_rebuild_parameter_with_state") => {
            Global::RebuildParameter
        }
        ("torch._tensor", "_rebuild_from_type_v2") => Global::RebuildFromType,
        ("torch", "UntypedStorage") => Global::UntypedStorage,
        ("torch", n) => {
            if let Some(d) = storage_class_dtype(n) {
                Global::StorageType(d)
            } else if let Some(d) = torch_attr_dtype(n) {
                Global::Dtype(d)
            } else {
                Global::Other(format!("{module}.{name}"))
            }
        }
        _ => Global::Other(format!("{module}.{name}")),
    }
}

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    what: &'a str,
    objs: Vec<Obj>,
    stack: Vec<Id>,
    marks: Vec<usize>,
    memo: HashMap<u64, Id>,
    /// Offset and opcode being run, for error messages.
    op_at: usize,
    op: u8,
}

/// Runs a pickle. `what` names the input in errors (e.g. `model.pth: archive/data.pkl`).
pub fn unpickle(data: &[u8], what: &str) -> Result<Pickle> {
    let mut m = Machine {
        data,
        pos: 0,
        what,
        objs: Vec::new(),
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        op_at: 0,
        op: 0,
    };
    let root = m.run()?;
    Ok(Pickle { objs: m.objs, root })
}

impl<'a> Machine<'a> {
    fn err(&self, detail: impl std::fmt::Display) -> Error {
        Error::invalid(
            "pickle",
            format!(
                "{}: opcode {} (0x{:02x}) at byte {}: {detail}",
                self.what,
                opcode_name(self.op),
                self.op,
                self.op_at
            ),
        )
    }

    fn bytes(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len());
        match end {
            Some(end) => {
                let s = &self.data[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            None => Err(self.err(format!(
                "needs {n} more bytes but the pickle ends after {} (truncated file?)",
                self.data.len() - self.pos
            ))),
        }
    }

    fn u8(&mut self) -> Result<u8> {
        Ok(self.bytes(1)?[0])
    }
    fn u16(&mut self) -> Result<u16> {
        Ok(u16::from_le_bytes(self.bytes(2)?.try_into().unwrap()))
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.bytes(4)?.try_into().unwrap()))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.bytes(8)?.try_into().unwrap()))
    }
    fn len64(&mut self) -> Result<usize> {
        let n = self.u64()?;
        usize::try_from(n).map_err(|_| self.err(format!("length {n} is too large")))
    }

    fn line(&mut self) -> Result<&'a str> {
        let rest = &self.data[self.pos..];
        let Some(n) = rest.iter().position(|&b| b == b'\n') else {
            return Err(self.err("no end of line (truncated file?)"));
        };
        self.pos += n + 1;
        std::str::from_utf8(&rest[..n]).map_err(|_| self.err("line is not UTF-8"))
    }

    fn push_obj(&mut self, o: Obj) {
        self.objs.push(o);
        self.stack.push(self.objs.len() - 1);
    }

    fn pop(&mut self) -> Result<Id> {
        if self.marks.last().is_some_and(|&m| self.stack.len() <= m) {
            return Err(self.err("pops past a MARK"));
        }
        match self.stack.pop() {
            Some(id) => Ok(id),
            None => Err(self.err("the stack is empty")),
        }
    }

    fn top(&self) -> Result<Id> {
        if self.marks.last().is_some_and(|&m| self.stack.len() <= m) {
            return Err(self.err("reads past a MARK"));
        }
        match self.stack.last() {
            Some(&id) => Ok(id),
            None => Err(self.err("the stack is empty")),
        }
    }

    /// Everything above the last MARK, removing the mark.
    fn pop_mark(&mut self) -> Result<Vec<Id>> {
        let Some(at) = self.marks.pop() else {
            return Err(self.err("no MARK on the stack"));
        };
        if at > self.stack.len() {
            return Err(self.err("MARK is above the stack"));
        }
        Ok(self.stack.split_off(at))
    }

    fn memo_get(&mut self, idx: u64) -> Result<()> {
        match self.memo.get(&idx) {
            Some(&id) => {
                self.stack.push(id);
                Ok(())
            }
            None => Err(self.err(format!("memo entry {idx} was never stored"))),
        }
    }

    fn memo_put(&mut self, idx: u64) -> Result<()> {
        let id = self.top()?;
        self.memo.insert(idx, id);
        Ok(())
    }

    fn str_of(&self, id: Id) -> Result<String> {
        match &self.objs[id] {
            Obj::Str(s) => Ok(s.clone()),
            _ => Err(self.err(format!("expected a string, found {}", self.describe(id)))),
        }
    }

    /// A value as an error message names it: "a tuple", "the integer 3", "global os.path.join".
    fn describe(&self, id: Id) -> String {
        match &self.objs[id] {
            Obj::None => "None".into(),
            Obj::Bool(b) => format!("the bool {}", if *b { "True" } else { "False" }),
            Obj::Int(v) => format!("the integer {v}"),
            Obj::Float(v) => format!("the float {v}"),
            Obj::Str(s) => {
                let short: String = s.chars().take(40).collect();
                format!("the string '{short}'{}", if short.len() < s.len() { "..." } else { "" })
            }
            Obj::Bytes(b) => format!("{} bytes", b.len()),
            Obj::Tuple(v) => format!("a tuple of {}", items(v.len())),
            Obj::List(v) => format!("a list of {}", items(v.len())),
            Obj::Dict(v) => format!("a dict of {}", items(v.len())),
            Obj::Global(g) => format!("global {}", g.python_name()),
            Obj::Storage { .. } => "a storage".into(),
            Obj::Tensor(_) => "a tensor".into(),
            Obj::Opaque { class, .. } => format!("an object of class {class}"),
        }
    }

    /// The global `module.name`, or an error if it is one that exists to run code.
    fn global(&self, module: &str, name: &str) -> Result<Obj> {
        if refused_global(module, name) {
            return Err(self.err(format!(
                "refusing to load global {module}.{name}: it can run code, and a checkpoint needs only \
                 PyTorch's tensor-rebuild functions, storages and plain data"
            )));
        }
        Ok(Obj::Global(resolve_global(module, name)))
    }

    fn int_of(&self, id: Id) -> Result<i64> {
        match &self.objs[id] {
            Obj::Int(v) => Ok(*v),
            Obj::Bool(b) => Ok(*b as i64),
            _ => Err(self.err(format!("expected an integer, found {}", self.describe(id)))),
        }
    }

    fn uint_of(&self, id: Id, what: &str) -> Result<u64> {
        let v = self.int_of(id)?;
        u64::try_from(v).map_err(|_| self.err(format!("{what} is negative ({v})")))
    }

    fn items_of(&self, id: Id) -> Result<Vec<Id>> {
        match &self.objs[id] {
            Obj::Tuple(v) | Obj::List(v) => Ok(v.clone()),
            _ => Err(self.err(format!("expected a tuple, found {}", self.describe(id)))),
        }
    }

    fn uint_list(&self, id: Id, what: &str) -> Result<Vec<u64>> {
        self.items_of(id)?.into_iter().map(|i| self.uint_of(i, what)).collect()
    }

    fn long(&self, bytes: &[u8]) -> Result<i64> {
        if bytes.is_empty() {
            return Ok(0);
        }
        if bytes.len() > 8 {
            // Only accept longer encodings that are sign extensions of a 64-bit value.
            let (lo, hi) = bytes.split_at(8);
            let fill = if lo[7] & 0x80 != 0 { 0xff } else { 0 };
            if hi.iter().any(|&b| b != fill) {
                return Err(self.err("integer does not fit in 64 bits"));
            }
            return self.long(lo);
        }
        let mut buf = if bytes[bytes.len() - 1] & 0x80 != 0 { [0xffu8; 8] } else { [0u8; 8] };
        buf[..bytes.len()].copy_from_slice(bytes);
        Ok(i64::from_le_bytes(buf))
    }

    fn run(&mut self) -> Result<Id> {
        loop {
            self.op_at = self.pos;
            self.op = 0;
            let op = match self.data.get(self.pos) {
                Some(&b) => b,
                None => {
                    return Err(Error::invalid(
                        "pickle",
                        format!("{}: ends at byte {} without STOP (truncated file?)", self.what, self.pos),
                    ));
                }
            };
            self.pos += 1;
            self.op = op;
            match op {
                0x80 => {
                    let proto = self.u8()?;
                    if proto > 5 {
                        return Err(self.err(format!("unsupported pickle protocol {proto}")));
                    }
                }
                0x95 => {
                    self.u64()?; // FRAME: a length hint only
                }
                b'.' => {
                    return self.pop();
                }
                b'(' => self.marks.push(self.stack.len()),
                b'0' => {
                    if self.marks.last() == Some(&self.stack.len()) {
                        self.marks.pop();
                    } else {
                        self.pop()?;
                    }
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let t = self.top()?;
                    self.stack.push(t);
                }
                b'N' => self.push_obj(Obj::None),
                0x88 => self.push_obj(Obj::Bool(true)),
                0x89 => self.push_obj(Obj::Bool(false)),
                b'J' => {
                    let v = self.u32()? as i32 as i64;
                    self.push_obj(Obj::Int(v));
                }
                b'K' => {
                    let v = self.u8()? as i64;
                    self.push_obj(Obj::Int(v));
                }
                b'M' => {
                    let v = self.u16()? as i64;
                    self.push_obj(Obj::Int(v));
                }
                0x8a => {
                    let n = self.u8()? as usize;
                    let b = self.bytes(n)?;
                    let v = self.long(b)?;
                    self.push_obj(Obj::Int(v));
                }
                0x8b => {
                    let n = self.u32()? as usize;
                    let b = self.bytes(n)?;
                    let v = self.long(b)?;
                    self.push_obj(Obj::Int(v));
                }
                b'I' | b'L' => {
                    let line = self.line()?.trim_end_matches('L');
                    let o = match line {
                        "00" => Obj::Bool(false),
                        "01" => Obj::Bool(true),
                        s => Obj::Int(s.parse().map_err(|_| self.err(format!("bad integer '{s}'")))?),
                    };
                    self.push_obj(o);
                }
                b'G' => {
                    let v = f64::from_be_bytes(self.bytes(8)?.try_into().unwrap());
                    self.push_obj(Obj::Float(v));
                }
                b'F' => {
                    let line = self.line()?;
                    let v = line.parse().map_err(|_| self.err(format!("bad float '{line}'")))?;
                    self.push_obj(Obj::Float(v));
                }
                b'X' | 0x8c | 0x8d => {
                    let n = match op {
                        b'X' => self.u32()? as usize,
                        0x8c => self.u8()? as usize,
                        _ => self.len64()?,
                    };
                    let b = self.bytes(n)?;
                    // Python may write lone surrogates ('surrogatepass'); keep what can be kept.
                    self.push_obj(Obj::Str(String::from_utf8_lossy(b).into_owned()));
                }
                b'T' | b'U' => {
                    let n = if op == b'T' { self.u32()? as usize } else { self.u8()? as usize };
                    let b = self.bytes(n)?;
                    // Python 2 str: bytes, read as Latin-1 as Python 3 does with encoding='latin1'.
                    self.push_obj(Obj::Str(b.iter().map(|&c| c as char).collect()));
                }
                b'B' | b'C' | 0x8e | 0x96 => {
                    let n = match op {
                        b'B' => self.u32()? as usize,
                        b'C' => self.u8()? as usize,
                        _ => self.len64()?,
                    };
                    let b = self.bytes(n)?.to_vec();
                    self.push_obj(Obj::Bytes(b));
                }
                b'}' => self.push_obj(Obj::Dict(Vec::new())),
                b']' => self.push_obj(Obj::List(Vec::new())),
                b')' => self.push_obj(Obj::Tuple(Vec::new())),
                0x8f => self.push_obj(Obj::List(Vec::new())),
                b't' => {
                    let items = self.pop_mark()?;
                    self.push_obj(Obj::Tuple(items));
                }
                b'l' | 0x91 => {
                    let items = self.pop_mark()?;
                    self.push_obj(Obj::List(items));
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let floor = self.marks.last().copied().unwrap_or(0);
                    if self.stack.len() < floor + n {
                        return Err(self.err("the stack is too short"));
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    self.push_obj(Obj::Tuple(items));
                }
                b'd' => {
                    let items = self.pop_mark()?;
                    if items.len() % 2 != 0 {
                        return Err(self.err("odd number of items for a dict"));
                    }
                    let pairs = items.chunks(2).map(|p| (p[0], p[1])).collect();
                    self.push_obj(Obj::Dict(pairs));
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    let d = self.top()?;
                    self.set_items(d, &[k, v])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    if items.len() % 2 != 0 {
                        return Err(self.err("odd number of items for SETITEMS"));
                    }
                    let d = self.top()?;
                    self.set_items(d, &items)?;
                }
                b'a' => {
                    let v = self.pop()?;
                    let l = self.top()?;
                    self.append(l, &[v])?;
                }
                b'e' | 0x90 => {
                    let items = self.pop_mark()?;
                    let l = self.top()?;
                    self.append(l, &items)?;
                }
                b'q' => {
                    let i = self.u8()? as u64;
                    self.memo_put(i)?;
                }
                b'r' => {
                    let i = self.u32()? as u64;
                    self.memo_put(i)?;
                }
                b'p' => {
                    let line = self.line()?;
                    let i = line.parse().map_err(|_| self.err(format!("bad memo index '{line}'")))?;
                    self.memo_put(i)?;
                }
                0x94 => {
                    let i = self.memo.len() as u64;
                    self.memo_put(i)?;
                }
                b'h' => {
                    let i = self.u8()? as u64;
                    self.memo_get(i)?;
                }
                b'j' => {
                    let i = self.u32()? as u64;
                    self.memo_get(i)?;
                }
                b'g' => {
                    let line = self.line()?;
                    let i = line.parse().map_err(|_| self.err(format!("bad memo index '{line}'")))?;
                    self.memo_get(i)?;
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    let g = self.global(module, name)?;
                    self.push_obj(g);
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (module, name) = (self.str_of(module)?, self.str_of(name)?);
                    let g = self.global(&module, &name)?;
                    self.push_obj(g);
                }
                b'R' => {
                    let args = self.pop()?;
                    let func = self.pop()?;
                    let o = self.reduce(func, args)?;
                    self.push_obj(o);
                }
                0x81 => {
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    let o = self.reduce(cls, args)?;
                    self.push_obj(o);
                }
                0x92 => {
                    let _kwargs = self.pop()?;
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    let o = self.reduce(cls, args)?;
                    self.push_obj(o);
                }
                b'b' => {
                    let state = self.pop()?;
                    let target = self.top()?;
                    // Dicts and tensors ignore their state (an OrderedDict's `_metadata`, a
                    // tensor's Python attributes); opaque objects keep it for inspection.
                    if let Obj::Opaque { state: s, .. } = &mut self.objs[target] {
                        *s = Some(state);
                    }
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let o = self.persistent_load(pid)?;
                    self.push_obj(o);
                }
                _ => {
                    return Err(self.err("is not supported (state dicts saved by torch.save do not use it)"));
                }
            }
        }
    }

    fn set_items(&mut self, target: Id, items: &[Id]) -> Result<()> {
        let desc = self.describe(target);
        match &mut self.objs[target] {
            Obj::Dict(d) => {
                d.extend(items.chunks(2).map(|p| (p[0], p[1])));
                Ok(())
            }
            // Items of an object this machine does not model are dropped with it.
            Obj::Opaque { .. } => Ok(()),
            _ => Err(self.err(format!("cannot set items on {desc}"))),
        }
    }

    fn append(&mut self, target: Id, items: &[Id]) -> Result<()> {
        let desc = self.describe(target);
        match &mut self.objs[target] {
            Obj::List(l) => {
                l.extend_from_slice(items);
                Ok(())
            }
            Obj::Opaque { .. } => Ok(()),
            _ => Err(self.err(format!("cannot append to {desc}"))),
        }
    }

    fn persistent_load(&self, pid: Id) -> Result<Obj> {
        let items = self.items_of(pid)?;
        if items.len() != 5 || self.objs[items[0]].as_str_opt() != Some("storage") {
            return Err(self.err(format!(
                "persistent id is not ('storage', type, key, location, numel): {}",
                self.describe(pid)
            )));
        }
        let dtype = match &self.objs[items[1]] {
            Obj::Global(Global::StorageType(d)) => Some(*d),
            Obj::Global(Global::UntypedStorage) => None,
            _ => {
                return Err(self.err(format!("unsupported storage type {}", self.describe(items[1]))));
            }
        };
        let key = match &self.objs[items[2]] {
            Obj::Str(s) => s.clone(),
            Obj::Int(i) => i.to_string(),
            _ => return Err(self.err("storage key is not a string")),
        };
        let numel = self.uint_of(items[4], "storage size")?;
        Ok(Obj::Storage { dtype, key, numel })
    }

    /// Calls a known rebuild function, or records an opaque instance of an unknown class.
    fn reduce(&mut self, func: Id, args: Id) -> Result<Obj> {
        self.reduce_at(func, args, 0)
    }

    fn reduce_at(&mut self, func: Id, args: Id, depth: usize) -> Result<Obj> {
        if depth > 4 {
            return Err(self.err("tensor rebuild functions nested too deeply"));
        }
        let g = match &self.objs[func] {
            Obj::Global(g) => g.clone(),
            _ => return Err(self.err(format!("cannot call {}", self.describe(func)))),
        };
        match g {
            Global::Dict => Ok(Obj::Dict(Vec::new())),
            Global::RebuildTensor | Global::RebuildTensorV3 => {
                let a = self.items_of(args)?;
                let need = if g == Global::RebuildTensorV3 { 7 } else { 4 };
                if a.len() < need {
                    return Err(self.err(format!("tensor rebuild takes {need}+ arguments, got {}", a.len())));
                }
                let (key, storage_dtype, storage_numel) = match &self.objs[a[0]] {
                    Obj::Storage { dtype, key, numel } => (key.clone(), *dtype, *numel),
                    _ => return Err(self.err(format!("tensor storage is {}", self.describe(a[0])))),
                };
                let offset = self.uint_of(a[1], "storage offset")?;
                let size = self.uint_list(a[2], "tensor size")?;
                let stride = self.uint_list(a[3], "tensor stride")?;
                if size.len() != stride.len() {
                    return Err(self.err(format!(
                        "tensor size has {} dims but stride has {}",
                        size.len(),
                        stride.len()
                    )));
                }
                let (dtype, storage_numel) = if g == Global::RebuildTensorV3 {
                    let d = match &self.objs[a[6]] {
                        Obj::Global(Global::Dtype(d)) => *d,
                        _ => {
                            return Err(self.err(format!("unsupported tensor dtype {}", self.describe(a[6]))));
                        }
                    };
                    // An untyped storage counts bytes.
                    let numel =
                        if storage_dtype.is_none() { storage_numel / d.size() as u64 } else { storage_numel };
                    (d, numel)
                } else {
                    match storage_dtype {
                        Some(d) => (d, storage_numel),
                        None => return Err(self.err("an untyped storage needs _rebuild_tensor_v3")),
                    }
                };
                Ok(Obj::Tensor(TensorRef { key, dtype, storage_numel, offset, size, stride }))
            }
            Global::RebuildParameter => {
                let a = self.items_of(args)?;
                match a.first().map(|&i| &self.objs[i]) {
                    Some(Obj::Tensor(t)) => Ok(Obj::Tensor(t.clone())),
                    _ => Err(self.err("parameter data is not a tensor")),
                }
            }
            Global::RebuildFromType => {
                // (func, new_type, args, state): the subclass is dropped, func(*args) is kept.
                let a = self.items_of(args)?;
                if a.len() < 3 {
                    return Err(self.err("_rebuild_from_type_v2 takes 4 arguments"));
                }
                self.reduce_at(a[0], a[2], depth + 1)
            }
            Global::StorageType(_) | Global::UntypedStorage | Global::Dtype(_) => {
                Err(self.err(format!("cannot call {}: it is not a function", g.python_name())))
            }
            Global::Other(class) => Ok(Obj::Opaque { class, state: None }),
        }
    }
}

impl Obj {
    fn as_str_opt(&self) -> Option<&str> {
        match self {
            Obj::Str(s) => Some(s),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_pickles() {
        // pickle.dumps({'a': 1, 'b': [True, None, 2.5], 'c': (1, 2)}, protocol=2)
        let p = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01K\x01X\x01\x00\x00\x00bq\x02]q\x03(\x88NG@\x04\x00\x00\x00\x00\x00\x00eX\x01\x00\x00\x00cq\x04K\x01K\x02\x86q\x05u.";
        let r = unpickle(p, "test").unwrap();
        let Obj::Dict(d) = r.get(r.root) else { panic!() };
        assert_eq!(d.len(), 3);
        assert_eq!(r.as_str(d[0].0), Some("a"));
        assert!(matches!(r.get(d[0].1), Obj::Int(1)));
        let Obj::List(l) = r.get(d[1].1) else { panic!() };
        assert!(matches!(r.get(l[0]), Obj::Bool(true)));
        assert!(matches!(r.get(l[2]), Obj::Float(v) if *v == 2.5));
        let Obj::Tuple(t) = r.get(d[2].1) else { panic!() };
        assert_eq!(t.len(), 2);
    }

    fn message(p: &[u8]) -> String {
        match unpickle(p, "test.pkl") {
            Ok(_) => panic!("expected an error"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn messages_name_values_as_python_does() {
        // GLOBAL and STACK_GLOBAL of a name that runs code.
        for p in [&b"cos\nsystem\n."[..], b"\x80\x04\x8c\x02os\x94\x8c\x06system\x94\x93."] {
            let e = message(p);
            assert!(e.contains("refusing to load global os.system:") && e.contains("tensor-rebuild"), "{e}");
        }
        let e = message(b"c__builtin__\neval\n.");
        assert!(e.contains("refusing to load global __builtin__.eval"), "{e}");
        // (3,)(): calling a tuple.
        let e = message(b"\x80\x02K\x03\x85)R.");
        assert!(e.contains("cannot call a tuple of 1 item"), "{e}");
        let e = message(b"\x80\x02ctorch\nFloatStorage\n)R.");
        assert!(e.contains("cannot call the torch storage type of float32: it is not a function"), "{e}");
        let e = message(b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\n(X\x01\x00\x00\x00aK\x00))tR.");
        assert!(e.contains("tensor storage is the string 'a'"), "{e}");
        assert!(!e.contains("Str(") && !e.contains("Tuple("), "{e}");
        // Data classes a checkpoint pickles (training arguments, paths) still load, as globals.
        let r = unpickle(b"\x80\x02cargparse\nNamespace\n.", "args").unwrap();
        assert_eq!(r.type_name(r.root), "global argparse.Namespace");
        let r = unpickle(b"\x80\x02ccollections\nOrderedDict\n.", "od").unwrap();
        assert_eq!(r.type_name(r.root), "global collections.OrderedDict");
    }

    #[test]
    fn errors_not_panics() {
        let p = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01K\x01X\x01\x00\x00\x00bq\x02]q\x03(\x88NG@\x04\x00\x00\x00\x00\x00\x00eX\x01\x00\x00\x00cq\x04K\x01K\x02\x86q\x05u.";
        for n in 0..p.len() {
            assert!(unpickle(&p[..n], "cut").is_err());
        }
        // Every single-byte change either parses or errors.
        for i in 0..p.len() {
            for b in [0u8, 0x28, 0x2e, 0x71, 0x80, 0x93, 0xff] {
                let mut q = p.to_vec();
                q[i] = b;
                let _ = unpickle(&q, "mutated");
            }
        }
        let e = unpickle(b"\x80\x02P0\n.", "x.pkl").err().unwrap().to_string();
        assert!(e.contains("PERSID") && e.contains("x.pkl"), "{e}");
        assert!(unpickle(b"\x80\x02\x8a\x01\xff.", "t").is_ok());
        assert!(unpickle(b"\x80\x02\x8a\x09\x01\x00\x00\x00\x00\x00\x00\x00\x01.", "t").is_err());
    }

    #[test]
    fn long1_sign() {
        let r = unpickle(b"\x80\x02\x8a\x02\x00\xff.", "t").unwrap();
        assert!(matches!(r.get(r.root), Obj::Int(-256)));
    }
}
