//! A strict, non-executing unpickler for CALVIN's pickled side files (protocols 2-5).
//!
//! Parsing builds an arena of nodes; memo GETs reuse a node (Python aliasing, no copies), so a
//! "billion laughs" pickle costs no memory. Nothing is ever called: `REDUCE`/`NEWOBJ`/`BUILD`
//! only record (class, args, state). A second pass, [`Unpickled::to_py`], interprets the few
//! classes CALVIN files contain (numpy arrays, dtypes and scalars, `_codecs.encode`,
//! `OrderedDict`, omegaconf containers) and maps any other object to a plain value, with a depth
//! limit and a budget so that cycles and shared subtrees cannot blow up.

use crate::error::{Error, Result};

type Id = usize;

#[derive(Debug, Clone)]
enum Node {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    /// Taken (not copied) into the value when only one node refers to it: an array's data
    /// is the bulk of a side file (a 60 MB `auto_lang_ann.npy` is 59 MB of embeddings).
    Bytes(std::cell::RefCell<Vec<u8>>),
    List(Vec<Id>),
    Tuple(Vec<Id>),
    Dict(Vec<(Id, Id)>),
    Set(Vec<Id>),
    Global(String, String),
    /// `class(*args)` recorded, never run; `state` from BUILD, `items`/`pairs` from APPEND(S) and
    /// SETITEM(S) applied to it (list and dict subclasses).
    Object {
        class: Id,
        args: Id,
        state: Option<Id>,
        items: Vec<Id>,
        pairs: Vec<(Id, Id)>,
    },
}

impl Node {
    /// Every node this one refers to (once per reference).
    fn for_each_child(&self, mut f: impl FnMut(Id)) {
        match self {
            Node::List(v) | Node::Tuple(v) | Node::Set(v) => v.iter().for_each(|&c| f(c)),
            Node::Dict(kv) => kv.iter().for_each(|&(k, v)| {
                f(k);
                f(v)
            }),
            Node::Object {
                class,
                args,
                state,
                items,
                pairs,
            } => {
                [*class, *args].into_iter().chain(*state).for_each(&mut f);
                items.iter().for_each(|&c| f(c));
                pairs.iter().for_each(|&(k, v)| {
                    f(k);
                    f(v)
                });
            }
            _ => {}
        }
    }
}

/// The decoded value, in plain terms.
#[derive(Debug, Clone, PartialEq)]
pub enum Py {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    /// Lists, tuples and sets alike.
    List(Vec<Py>),
    Dict(Vec<(Py, Py)>),
    Array(NdArray),
    /// An object we do not model, by its class path.
    Opaque(String),
}

#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    /// numpy type string, e.g. `<f4`, `|O`.
    pub descr: String,
    pub shape: Vec<u64>,
    pub fortran_order: bool,
    /// Raw bytes for numeric dtypes.
    pub data: Vec<u8>,
    /// Elements for object arrays.
    pub objects: Vec<Py>,
}

impl Py {
    pub fn get(&self, key: &str) -> Option<&Py> {
        match self {
            Py::Dict(kv) => kv
                .iter()
                .find(|(k, _)| matches!(k, Py::Str(s) if s == key))
                .map(|(_, v)| v),
            _ => None,
        }
    }
    pub fn kind(&self) -> &'static str {
        match self {
            Py::None => "None",
            Py::Bool(_) => "bool",
            Py::Int(_) => "int",
            Py::Float(_) => "float",
            Py::Str(_) => "str",
            Py::Bytes(_) => "bytes",
            Py::List(_) => "list",
            Py::Dict(_) => "dict",
            Py::Array(_) => "ndarray",
            Py::Opaque(_) => "object",
        }
    }
}

/// Depth of nested values we accept: CALVIN's files nest 5 levels.
const MAX_DEPTH: usize = 64;
const MAX_MARKS: usize = 10_000;

pub struct Unpickled {
    nodes: Vec<Node>,
    root: Id,
}

struct Reader<'a> {
    b: &'a [u8],
    i: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: u64) -> Result<&'a [u8]> {
        let left = (self.b.len() - self.i) as u64;
        if n > left {
            return Err(Error::msg(format!(
                "pickle truncated: needs {n} bytes at offset {}, {left} left",
                self.i
            )));
        }
        let s = &self.b[self.i..self.i + n as usize];
        self.i += n as usize;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u64> {
        Ok(u16::from_le_bytes(self.take(2)?.try_into().unwrap()) as u64)
    }
    fn u32(&mut self) -> Result<u64> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()) as u64)
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn line(&mut self) -> Result<&'a str> {
        let rest = &self.b[self.i..];
        let n = rest
            .iter()
            .position(|&c| c == b'\n')
            .ok_or_else(|| Error::msg("pickle truncated in a text line"))?;
        self.i += n + 1;
        std::str::from_utf8(&rest[..n]).map_err(|_| Error::msg("pickle text line is not UTF-8"))
    }
}

fn utf8(b: &[u8]) -> Result<String> {
    String::from_utf8(b.to_vec()).map_err(|_| Error::msg("pickle string is not valid UTF-8"))
}

/// Little-endian two's complement, as LONG1/LONG4 store it.
fn long(b: &[u8]) -> Result<i64> {
    if b.is_empty() {
        return Ok(0);
    }
    if b.len() > 8 {
        return Err(Error::msg(format!(
            "pickle integer of {} bytes does not fit 64 bits",
            b.len()
        )));
    }
    let neg = b[b.len() - 1] & 0x80 != 0;
    let mut buf = [if neg { 0xff } else { 0 }; 8];
    buf[..b.len()].copy_from_slice(b);
    Ok(i64::from_le_bytes(buf))
}

pub fn unpickle(bytes: &[u8]) -> Result<Unpickled> {
    let mut r = Reader { b: bytes, i: 0 };
    let mut nodes: Vec<Node> = Vec::new();
    let mut stack: Vec<Id> = Vec::new();
    let mut marks: Vec<usize> = Vec::new();
    let mut memo: std::collections::HashMap<u64, Id> = Default::default();

    macro_rules! push {
        ($n:expr) => {{
            nodes.push($n);
            stack.push(nodes.len() - 1);
        }};
    }
    macro_rules! pop {
        () => {
            stack
                .pop()
                .ok_or_else(|| Error::msg(format!("pickle stack underflow at offset {}", r.i)))?
        };
    }
    macro_rules! top {
        () => {
            *stack
                .last()
                .ok_or_else(|| Error::msg(format!("pickle stack underflow at offset {}", r.i)))?
        };
    }
    macro_rules! pop_mark {
        () => {{
            let m = marks
                .pop()
                .ok_or_else(|| Error::msg(format!("pickle has no MARK at offset {}", r.i)))?;
            if m > stack.len() {
                return Err(Error::msg("pickle MARK is above the stack"));
            }
            stack.split_off(m)
        }};
    }

    loop {
        let at = r.i;
        let op = r.u8()?;
        match op {
            0x80 => {
                let v = r.u8()?;
                if v > 5 {
                    return Err(Error::msg(format!("unsupported pickle protocol {v}")));
                }
            }
            0x95 => {
                r.u64()?; // FRAME: a length hint only
            }
            b'.' => break,
            b'(' => {
                if marks.len() >= MAX_MARKS {
                    return Err(Error::msg("pickle nests MARKs too deeply"));
                }
                marks.push(stack.len())
            }
            b'N' => push!(Node::None),
            0x88 => push!(Node::Bool(true)),
            0x89 => push!(Node::Bool(false)),
            b'J' => push!(Node::Int(
                i32::from_le_bytes(r.take(4)?.try_into().unwrap()) as i64
            )),
            b'K' => push!(Node::Int(r.u8()? as i64)),
            b'M' => push!(Node::Int(r.u16()? as i64)),
            0x8a => {
                let n = r.u8()? as u64;
                push!(Node::Int(long(r.take(n)?)?))
            }
            0x8b => {
                let n = r.u32()?;
                push!(Node::Int(long(r.take(n)?)?))
            }
            b'I' => {
                let l = r.line()?;
                push!(match l {
                    "00" => Node::Bool(false),
                    "01" => Node::Bool(true),
                    _ => Node::Int(
                        l.parse()
                            .map_err(|_| Error::msg(format!("bad INT {l:?}")))?
                    ),
                })
            }
            b'G' => push!(Node::Float(f64::from_be_bytes(
                r.take(8)?.try_into().unwrap()
            ))),
            b'X' => {
                let n = r.u32()?;
                push!(Node::Str(utf8(r.take(n)?)?))
            }
            0x8c => {
                let n = r.u8()? as u64;
                push!(Node::Str(utf8(r.take(n)?)?))
            }
            0x8d => {
                let n = r.u64()?;
                push!(Node::Str(utf8(r.take(n)?)?))
            }
            // Python-2 str: bytes, decoded as latin-1 like numpy's `encoding='latin1'`.
            b'T' => {
                let n = r.u32()?;
                push!(Node::Str(r.take(n)?.iter().map(|&c| c as char).collect()))
            }
            b'U' => {
                let n = r.u8()? as u64;
                push!(Node::Str(r.take(n)?.iter().map(|&c| c as char).collect()))
            }
            b'B' => {
                let n = r.u32()?;
                push!(Node::Bytes(r.take(n)?.to_vec().into()))
            }
            b'C' => {
                let n = r.u8()? as u64;
                push!(Node::Bytes(r.take(n)?.to_vec().into()))
            }
            0x8e | 0x96 => {
                let n = r.u64()?;
                push!(Node::Bytes(r.take(n)?.to_vec().into()))
            }
            b')' => push!(Node::Tuple(vec![])),
            b']' => push!(Node::List(vec![])),
            b'}' => push!(Node::Dict(vec![])),
            0x8f => push!(Node::Set(vec![])),
            b't' => {
                let items = pop_mark!();
                push!(Node::Tuple(items))
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                if stack.len() < n {
                    return Err(Error::msg(format!("pickle stack underflow at offset {at}")));
                }
                let items = stack.split_off(stack.len() - n);
                push!(Node::Tuple(items))
            }
            b'l' => {
                let items = pop_mark!();
                push!(Node::List(items))
            }
            b'd' => {
                let items = pop_mark!();
                if items.len() % 2 != 0 {
                    return Err(Error::msg("pickle DICT with an odd number of items"));
                }
                push!(Node::Dict(items.chunks(2).map(|c| (c[0], c[1])).collect()))
            }
            0x91 => {
                let items = pop_mark!();
                push!(Node::Set(items))
            }
            b'a' | b'e' => {
                let items = if op == b'a' {
                    vec![pop!()]
                } else {
                    pop_mark!()
                };
                let target = top!();
                match &mut nodes[target] {
                    Node::List(v) | Node::Set(v) | Node::Object { items: v, .. } => v.extend(items),
                    _ => {
                        return Err(Error::msg(format!(
                            "pickle APPEND to a non-list at offset {at}"
                        )))
                    }
                }
            }
            0x90 => {
                let items = pop_mark!();
                let target = top!();
                match &mut nodes[target] {
                    Node::Set(v) | Node::Object { items: v, .. } => v.extend(items),
                    _ => {
                        return Err(Error::msg(format!(
                            "pickle ADDITEMS to a non-set at offset {at}"
                        )))
                    }
                }
            }
            b's' | b'u' => {
                let items = if op == b's' {
                    let v = pop!();
                    let k = pop!();
                    vec![k, v]
                } else {
                    pop_mark!()
                };
                if items.len() % 2 != 0 {
                    return Err(Error::msg("pickle SETITEMS with an odd number of items"));
                }
                let target = top!();
                let pairs = items.chunks(2).map(|c| (c[0], c[1]));
                match &mut nodes[target] {
                    Node::Dict(v) | Node::Object { pairs: v, .. } => v.extend(pairs),
                    _ => {
                        return Err(Error::msg(format!(
                            "pickle SETITEM on a non-dict at offset {at}"
                        )))
                    }
                }
            }
            b'0' => {
                pop!();
            }
            b'1' => {
                let _ = pop_mark!();
            }
            b'2' => {
                let t = top!();
                stack.push(t)
            }
            b'c' => {
                let module = r.line()?.to_string();
                let name = r.line()?.to_string();
                push!(Node::Global(module, name))
            }
            0x93 => {
                let name = pop!();
                let module = pop!();
                match (&nodes[module], &nodes[name]) {
                    (Node::Str(m), Node::Str(n)) => {
                        let g = Node::Global(m.clone(), n.clone());
                        push!(g)
                    }
                    _ => return Err(Error::msg("pickle STACK_GLOBAL needs two strings")),
                }
            }
            b'R' | 0x81 => {
                let args = pop!();
                let class = pop!();
                push!(Node::Object {
                    class,
                    args,
                    state: None,
                    items: vec![],
                    pairs: vec![]
                })
            }
            0x92 => {
                let _kwargs = pop!();
                let args = pop!();
                let class = pop!();
                push!(Node::Object {
                    class,
                    args,
                    state: None,
                    items: vec![],
                    pairs: vec![]
                })
            }
            b'b' => {
                let st = pop!();
                let target = top!();
                match &mut nodes[target] {
                    Node::Object { state, .. } => *state = Some(st),
                    _ => {
                        return Err(Error::msg(format!(
                            "pickle BUILD on a non-object at offset {at}"
                        )))
                    }
                }
            }
            b'q' => {
                let k = r.u8()? as u64;
                memo.insert(k, top!());
            }
            b'r' => {
                let k = r.u32()?;
                memo.insert(k, top!());
            }
            0x94 => {
                let k = memo.len() as u64;
                memo.insert(k, top!());
            }
            b'p' => {
                let k: u64 = r.line()?.parse().map_err(|_| Error::msg("bad PUT index"))?;
                memo.insert(k, top!());
            }
            b'h' | b'j' | b'g' => {
                let k = match op {
                    b'h' => r.u8()? as u64,
                    b'j' => r.u32()?,
                    _ => r.line()?.parse().map_err(|_| Error::msg("bad GET index"))?,
                };
                let id = *memo
                    .get(&k)
                    .ok_or_else(|| Error::msg(format!("pickle memo {k} unset at offset {at}")))?;
                stack.push(id)
            }
            _ => {
                return Err(Error::msg(format!(
                    "unsupported pickle opcode 0x{op:02x} at offset {at}"
                )));
            }
        }
    }
    let root = stack.pop().ok_or_else(|| Error::msg("pickle is empty"))?;
    Ok(Unpickled { nodes, root })
}

/// Output budget relative to the input. Honest CALVIN pickles share a lot: every `np.int64` in
/// `indx` refers to one memoized dtype (~15 nodes each time it is converted) and repeated task
/// names and instructions are memo references to one string, so 4x (the first limit) refused a
/// real-sized `auto_lang_ann.npy` (624 annotations, found by the 80k-frame benchmark). A memo
/// bomb doubles per level, so it still hits these within a few more levels.
///
/// A converted dtype is cached by node (it becomes one string), so a shared dtype costs one node
/// per use, not its ~15: that let the factor drop from 64 (+1M) to 8 (+256k; the 25,000-annotation
/// test passes at 2). At 64, a 68 KB pickle of nested shared lists (found by cargo-fuzz) expanded
/// to 5.4M values, 1.5 GB; now it is refused at 240 MB.
const NODE_FACTOR: u64 = 8;
const NODE_BASE: u64 = 1 << 18;
const BYTE_FACTOR: u64 = 16;

/// Interpretation state: depth guard, a budget on output size (nodes and bytes), and the dtypes
/// already converted.
struct Interp<'a> {
    nodes: &'a [Node],
    /// How many nodes (and the root) refer to each node.
    uses: Vec<u32>,
    budget_nodes: u64,
    budget_bytes: u64,
    dtypes: std::collections::HashMap<Id, Py>,
}

impl Unpickled {
    /// Map to plain values. Shared subtrees are copied, within a budget tied to the input size.
    pub fn to_py(&self, input_len: usize) -> Result<Py> {
        let mut uses = vec![0u32; self.nodes.len()];
        let mut refer = |id: Id| uses[id] = uses[id].saturating_add(1);
        refer(self.root);
        for n in &self.nodes {
            n.for_each_child(&mut refer);
        }
        let mut it = Interp {
            nodes: &self.nodes,
            uses,
            budget_nodes: NODE_FACTOR * self.nodes.len() as u64 + NODE_BASE,
            budget_bytes: BYTE_FACTOR * input_len as u64 + (16 << 20),
            dtypes: Default::default(),
        };
        it.py(self.root, 0)
    }
}

impl Interp<'_> {
    fn spend(&mut self, nodes: u64, bytes: u64) -> Result<()> {
        if nodes > self.budget_nodes || bytes > self.budget_bytes {
            return Err(Error::msg(
                "pickle expands beyond its own size (shared or cyclic references)",
            ));
        }
        self.budget_nodes -= nodes;
        self.budget_bytes -= bytes;
        Ok(())
    }

    fn global(&self, id: Id) -> Option<(&str, &str)> {
        match &self.nodes[id] {
            Node::Global(m, n) => Some((m.as_str(), n.as_str())),
            _ => None,
        }
    }

    fn py(&mut self, id: Id, depth: usize) -> Result<Py> {
        if depth > MAX_DEPTH {
            return Err(Error::msg(format!(
                "pickle nests deeper than {MAX_DEPTH} levels"
            )));
        }
        self.spend(1, 0)?;
        let d = depth + 1;
        Ok(match &self.nodes[id] {
            Node::None => Py::None,
            Node::Bool(b) => Py::Bool(*b),
            Node::Int(i) => Py::Int(*i),
            Node::Float(f) => Py::Float(*f),
            Node::Str(s) => {
                self.spend(0, s.len() as u64)?;
                Py::Str(s.clone())
            }
            Node::Bytes(b) => {
                self.spend(0, b.borrow().len() as u64)?;
                if self.uses[id] <= 1 {
                    Py::Bytes(b.take())
                } else {
                    Py::Bytes(b.borrow().clone())
                }
            }
            Node::List(v) | Node::Tuple(v) | Node::Set(v) => Py::List(self.list(v, d)?),
            Node::Dict(kv) => Py::Dict(self.pairs(kv, d)?),
            Node::Global(m, n) => Py::Opaque(format!("{m}.{n}")),
            Node::Object {
                class,
                args,
                state,
                items,
                pairs,
            } => {
                let (class, args, state) = (*class, *args, *state);
                let is_dtype =
                    matches!(self.global(class), Some((m, "dtype")) if m.starts_with("numpy"));
                if let Some(py) = self.dtypes.get(&id).filter(|_| is_dtype) {
                    return Ok(py.clone());
                }
                let (items, pairs) = (items.clone(), pairs.clone());
                let py = self.object(class, args, state, &items, &pairs, d)?;
                if is_dtype {
                    self.dtypes.insert(id, py.clone());
                }
                py
            }
        })
    }

    fn list(&mut self, v: &[Id], d: usize) -> Result<Vec<Py>> {
        v.iter().map(|&c| self.py(c, d)).collect()
    }
    fn pairs(&mut self, kv: &[(Id, Id)], d: usize) -> Result<Vec<(Py, Py)>> {
        kv.iter()
            .map(|&(k, v)| Ok((self.py(k, d)?, self.py(v, d)?)))
            .collect()
    }

    /// Key lookup on a raw dict node, without converting the rest (which may be cyclic).
    fn raw_get(&self, id: Id, key: &str) -> Option<Id> {
        match &self.nodes[id] {
            Node::Dict(kv) => kv
                .iter()
                .find(|(k, _)| matches!(&self.nodes[*k], Node::Str(s) if s == key))
                .map(|&(_, v)| v),
            // (dict, slotstate) form of __reduce_ex__ state
            Node::Tuple(v) if v.len() == 2 => self.raw_get(v[0], key),
            _ => None,
        }
    }

    fn object(
        &mut self,
        class: Id,
        args: Id,
        state: Option<Id>,
        items: &[Id],
        pairs: &[(Id, Id)],
        d: usize,
    ) -> Result<Py> {
        let (module, name) = match self.global(class) {
            Some((m, n)) => (m.to_string(), n.to_string()),
            None => return Ok(Py::Opaque("<object of a computed class>".into())),
        };
        let numpy = module == "numpy" || module.starts_with("numpy.");
        let known = numpy
            && matches!(
                name.as_str(),
                "_reconstruct" | "ndarray" | "dtype" | "scalar"
            )
            || module == "_codecs" && name == "encode";
        if !known {
            // Anything else (omegaconf ListConfig/DictConfig/AnyNode, OrderedDict, ...) becomes a
            // plain value: its list/dict contents if it is a container subclass, its omegaconf
            // `_content`/`_val` if it has one, else an opaque marker. Only that part is converted:
            // omegaconf nodes point back at their `_parent`.
            if !items.is_empty() {
                return Ok(Py::List(self.list(items, d)?));
            }
            if !pairs.is_empty() || name == "OrderedDict" {
                return Ok(Py::Dict(self.pairs(pairs, d)?));
            }
            if let Some(st) = state {
                if let Some(c) = self.raw_get(st, "_content") {
                    return self.py(c, d);
                }
                if let Some(v) = self.raw_get(st, "_val") {
                    return self.py(v, d);
                }
            }
            return Ok(Py::Opaque(format!("{module}.{name}")));
        }
        let args_py = self.py(args, d)?;
        let state_py = match state {
            Some(s) => Some(self.py(s, d)?),
            None => None,
        };
        let arg = |i: usize| match &args_py {
            Py::List(v) => v.get(i).cloned(),
            _ => None,
        };
        Ok(match name.as_str() {
            "_reconstruct" | "ndarray" => ndarray(state_py)?,
            "dtype" => {
                // dtype('f4', align, copy), BUILD state (version, byteorder, ...).
                let base = match arg(0) {
                    Some(Py::Str(s)) => s,
                    _ => return Err(Error::msg("numpy.dtype without a type string")),
                };
                let order = match &state_py {
                    Some(Py::List(st)) => match st.get(1) {
                        Some(Py::Str(o)) => o.clone(),
                        _ => "|".into(),
                    },
                    _ => "|".into(),
                };
                Py::Str(dtype_descr(&base, &order))
            }
            "scalar" => {
                let (descr, data) = match (arg(0), arg(1)) {
                    (Some(Py::Str(d)), Some(Py::Bytes(b))) => (d, b),
                    _ => return Err(Error::msg("numpy scalar without dtype and bytes")),
                };
                scalar(&descr, &data)?
            }
            // Protocol-2 pickles spell bytes as _codecs.encode(str, 'latin1').
            _ => match (arg(0), arg(1)) {
                (Some(Py::Str(s)), Some(Py::Str(enc))) if enc == "latin1" || enc == "latin-1" => {
                    Py::Bytes(s.chars().map(|c| c as u32 as u8).collect())
                }
                _ => return Err(Error::msg("_codecs.encode with unexpected arguments")),
            },
        })
    }
}

fn dtype_descr(base: &str, order: &str) -> String {
    let b = base.trim_start_matches(['<', '>', '|', '=']);
    if b.starts_with('O') {
        return "|O".into(); // numpy pickles the object dtype as 'O8'
    }
    let o = match order {
        _ if b.len() == 2 && b.ends_with('1') => "|",
        "=" | "|" => "<",
        o => o,
    };
    format!("{o}{b}")
}

fn ndarray(state: Option<Py>) -> Result<Py> {
    // ndarray.__setstate__((version, shape, dtype, is_fortran, data)).
    let mut st = match state {
        Some(Py::List(v)) => v,
        _ => return Err(Error::msg("numpy array without state")),
    };
    let st = if st.len() == 5 {
        &mut st[1..]
    } else {
        &mut st[..]
    };
    if st.len() != 4 {
        return Err(Error::msg("numpy array state has an unexpected form"));
    }
    let shape: Vec<u64> = match &st[0] {
        Py::List(v) => v
            .iter()
            .map(|d| match d {
                Py::Int(i) if *i >= 0 => Ok(*i as u64),
                _ => Err(Error::msg("numpy array shape is not a tuple of ints")),
            })
            .collect::<Result<_>>()?,
        _ => return Err(Error::msg("numpy array shape is not a tuple")),
    };
    let descr = match &st[1] {
        Py::Str(s) => s.clone(),
        _ => return Err(Error::msg("numpy array dtype not understood")),
    };
    let fortran_order = matches!(st[2], Py::Bool(true));
    let count = shape
        .iter()
        .try_fold(1u64, |a, &d| a.checked_mul(d))
        .ok_or_else(|| Error::msg("numpy array shape overflows"))?;
    let mut arr = NdArray {
        descr,
        shape,
        fortran_order,
        data: vec![],
        objects: vec![],
    };
    match std::mem::replace(&mut st[3], Py::None) {
        Py::Bytes(b) => {
            let item = arr
                .descr
                .get(2..)
                .and_then(|s| s.parse::<u64>().ok())
                .unwrap_or(1);
            if count.checked_mul(item) != Some(b.len() as u64) {
                return Err(Error::msg(format!(
                    "numpy array {} {:?}: {} data bytes, expected {}",
                    arr.descr,
                    arr.shape,
                    b.len(),
                    count.saturating_mul(item)
                )));
            }
            arr.data = b
        }
        Py::List(v) => {
            if v.len() as u64 != count {
                return Err(Error::msg(
                    "numpy object array: element count differs from shape",
                ));
            }
            arr.objects = v
        }
        _ => return Err(Error::msg("numpy array data is neither bytes nor a list")),
    }
    Ok(Py::Array(arr))
}

fn scalar(descr: &str, b: &[u8]) -> Result<Py> {
    let bad = || Error::msg(format!("numpy scalar {descr} with {} bytes", b.len()));
    let le = !descr.starts_with('>');
    let t = descr.trim_start_matches(['<', '>', '|', '=']);
    macro_rules! num {
        ($ty:ty, $n:expr) => {{
            let a: [u8; $n] = b.try_into().map_err(|_| bad())?;
            if le {
                <$ty>::from_le_bytes(a)
            } else {
                <$ty>::from_be_bytes(a)
            }
        }};
    }
    Ok(match t {
        "i8" => Py::Int(num!(i64, 8)),
        "i4" => Py::Int(num!(i32, 4) as i64),
        "i2" => Py::Int(num!(i16, 2) as i64),
        "i1" => Py::Int(num!(i8, 1) as i64),
        "u4" => Py::Int(num!(u32, 4) as i64),
        "u2" => Py::Int(num!(u16, 2) as i64),
        "u1" => Py::Int(num!(u8, 1) as i64),
        "u8" => Py::Int(i64::try_from(num!(u64, 8)).map_err(|_| bad())?),
        "f8" => Py::Float(num!(f64, 8)),
        "f4" => Py::Float(num!(f32, 4) as f64),
        "b1" => Py::Bool(b.first().copied().unwrap_or(0) != 0),
        _ => {
            return Err(Error::msg(format!(
                "numpy scalar of unsupported dtype {descr}"
            )))
        }
    })
}

/// Decode a pickle into plain values.
pub fn loads(bytes: &[u8]) -> Result<Py> {
    unpickle(bytes)?.to_py(bytes.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nested_lists_and_memo() {
        // pickle.dumps({'a': [1, (2, 'x')], 'b': None}, protocol=2) with a memo reuse.
        let p = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01]q\x02(K\x01K\x02X\x01\x00\x00\x00xq\x03\x86q\x04eX\x01\x00\x00\x00bq\x05h\x02u.";
        let v = loads(p).unwrap();
        assert_eq!(
            v.get("a"),
            Some(&Py::List(vec![
                Py::Int(1),
                Py::List(vec![Py::Int(2), Py::Str("x".into())])
            ]))
        );
        assert_eq!(v.get("b"), v.get("a"));
    }

    #[test]
    fn billion_laughs_is_refused() {
        // l0 = [1]; l1 = [l0, l0]; ... 60 levels through memo GETs.
        let mut p = b"\x80\x04]\x94K\x01a".to_vec();
        for i in 0..60u8 {
            p.extend(b"]\x94(h");
            p.push(i);
            p.push(b'h');
            p.push(i);
            p.push(b'e');
        }
        p.push(b'.');
        let e = loads(&p).unwrap_err().to_string();
        assert!(e.contains("expands beyond") || e.contains("deeper"), "{e}");
    }

    #[test]
    fn huge_length_is_truncation_not_allocation() {
        let p = b"\x80\x04\x8d\xff\xff\xff\xff\xff\xff\xff\x7fabc";
        let e = loads(p).unwrap_err().to_string();
        assert!(
            e.contains("pickle truncated: needs 9223372036854775807 bytes"),
            "{e}"
        );
    }

    #[test]
    fn deep_nesting_is_refused() {
        let mut p = b"\x80\x04".to_vec();
        p.extend([b']'; 5000]);
        p.extend([b'a'; 4999]);
        p.push(b'.');
        let e = loads(&p).unwrap_err().to_string();
        assert!(e.contains("deeper than 64"), "{e}");
    }

    #[test]
    fn unknown_opcode_and_underflow() {
        assert!(loads(b"\x80\x04P0\n.")
            .unwrap_err()
            .to_string()
            .contains("unsupported pickle opcode 0x50"));
        assert!(loads(b"\x80\x04a.")
            .unwrap_err()
            .to_string()
            .contains("underflow"));
        assert!(loads(b"\x80\x04K")
            .unwrap_err()
            .to_string()
            .contains("truncated"));
    }

    #[test]
    fn globals_are_never_called() {
        // os.system('x') as REDUCE: recorded as an opaque object, nothing runs.
        let p = b"\x80\x02cos\nsystem\nX\x01\x00\x00\x00x\x85R.";
        assert_eq!(loads(p).unwrap(), Py::Opaque("os.system".into()));
    }
}
