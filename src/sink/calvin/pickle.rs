//! A small pickle writer for the side files `--to calvin` rewrites (`scene_info.npy`,
//! `auto_lang_ann.npy`): a 0-d object `.npy` holding plain dicts, lists, tuples, strings, ints,
//! numpy int64 scalars and numeric arrays, pickled as numpy 1.x's `np.save` pickles them
//! (protocol 3; `numpy.core.multiarray._reconstruct`, which numpy 2 also loads, silently).
//! Only these types: nothing here can express an object that runs code when loaded.

/// A value to pickle.
#[derive(Debug, Clone, PartialEq)]
pub enum Val {
    None,
    Bool(bool),
    /// A Python int.
    Int(i64),
    /// A `numpy.int64` scalar.
    I64(i64),
    Float(f64),
    Str(String),
    List(Vec<Val>),
    Tuple(Vec<Val>),
    Dict(Vec<(Val, Val)>),
    /// A numeric C-order array: numpy type string (`<f4`, `<i8`, `|u1`), shape, raw bytes.
    Array {
        descr: String,
        shape: Vec<u64>,
        data: Vec<u8>,
    },
}

const MARK: u8 = b'(';
const STOP: u8 = b'.';
const TUPLE: u8 = b't';
const EMPTY_TUPLE: u8 = b')';
const TUPLE1: u8 = 0x85;
const TUPLE2: u8 = 0x86;
const TUPLE3: u8 = 0x87;
const REDUCE: u8 = b'R';
const BUILD: u8 = b'b';
const NONE: u8 = b'N';
const NEWTRUE: u8 = 0x88;
const NEWFALSE: u8 = 0x89;
const EMPTY_LIST: u8 = b']';
const APPENDS: u8 = b'e';
const EMPTY_DICT: u8 = b'}';
const SETITEMS: u8 = b'u';

struct P(Vec<u8>);

impl P {
    fn op(&mut self, b: u8) {
        self.0.push(b);
    }

    fn global(&mut self, module: &str, name: &str) {
        self.0.push(b'c');
        self.0.extend(module.as_bytes());
        self.0.push(b'\n');
        self.0.extend(name.as_bytes());
        self.0.push(b'\n');
    }

    fn int(&mut self, v: i64) {
        if (0..256).contains(&v) {
            self.0.extend([b'K', v as u8]);
        } else if (0..65536).contains(&v) {
            self.0.push(b'M');
            self.0.extend((v as u16).to_le_bytes());
        } else if i32::try_from(v).is_ok() {
            self.0.push(b'J');
            self.0.extend((v as i32).to_le_bytes());
        } else {
            // LONG1: little-endian two's complement, 8 bytes always enough.
            self.0.extend([0x8a, 8]);
            self.0.extend(v.to_le_bytes());
        }
    }

    fn str(&mut self, s: &str) {
        self.0.push(b'X');
        self.0.extend((s.len() as u32).to_le_bytes());
        self.0.extend(s.as_bytes());
    }

    fn bytes(&mut self, b: &[u8]) {
        if b.len() < 256 {
            self.0.extend([b'C', b.len() as u8]);
        } else {
            self.0.push(b'B');
            self.0.extend((b.len() as u32).to_le_bytes());
        }
        self.0.extend(b);
    }

    /// `numpy.dtype(descr[1:], False, True)` with its state, as numpy pickles a dtype.
    fn dtype(&mut self, descr: &str) {
        let (order, code) = descr.split_at(1);
        let name = match code {
            "O" => "O8".to_string(),
            c => c.to_string(),
        };
        self.global("numpy", "dtype");
        self.str(&name);
        self.op(NEWFALSE);
        self.op(NEWTRUE);
        self.op(TUPLE3);
        self.op(REDUCE);
        self.op(MARK);
        self.int(3);
        self.str(order);
        self.op(NONE);
        self.op(NONE);
        self.op(NONE);
        self.int(-1);
        self.int(-1);
        self.int(if code == "O" { 63 } else { 0 });
        self.op(TUPLE);
        self.op(BUILD);
    }

    /// `_reconstruct(ndarray, (0,), b'b')` then BUILD `(1, shape, dtype, False, data)`.
    fn ndarray(&mut self, descr: &str, shape: &[u64], data: impl FnOnce(&mut P)) {
        self.global("numpy.core.multiarray", "_reconstruct");
        self.global("numpy", "ndarray");
        self.int(0);
        self.op(TUPLE1);
        self.bytes(b"b");
        self.op(TUPLE3);
        self.op(REDUCE);
        self.op(MARK);
        self.int(1);
        self.op(MARK);
        for &d in shape {
            self.int(d as i64);
        }
        self.op(TUPLE);
        self.dtype(descr);
        self.op(NEWFALSE);
        data(self);
        self.op(TUPLE);
        self.op(BUILD);
    }

    fn val(&mut self, v: &Val) {
        match v {
            Val::None => self.op(NONE),
            Val::Bool(b) => self.op(if *b { NEWTRUE } else { NEWFALSE }),
            Val::Int(i) => self.int(*i),
            Val::I64(i) => {
                self.global("numpy.core.multiarray", "scalar");
                self.dtype("<i8");
                self.bytes(&i.to_le_bytes());
                self.op(TUPLE2);
                self.op(REDUCE);
            }
            Val::Float(f) => {
                self.0.push(b'G');
                self.0.extend(f.to_be_bytes());
            }
            Val::Str(s) => self.str(s),
            Val::List(items) => {
                self.op(EMPTY_LIST);
                if !items.is_empty() {
                    self.op(MARK);
                    items.iter().for_each(|x| self.val(x));
                    self.op(APPENDS);
                }
            }
            Val::Tuple(items) => match items.len() {
                0 => self.op(EMPTY_TUPLE),
                n @ 1..=3 => {
                    items.iter().for_each(|x| self.val(x));
                    self.op([TUPLE1, TUPLE2, TUPLE3][n - 1]);
                }
                _ => {
                    self.op(MARK);
                    items.iter().for_each(|x| self.val(x));
                    self.op(TUPLE);
                }
            },
            Val::Dict(kv) => {
                self.op(EMPTY_DICT);
                if !kv.is_empty() {
                    self.op(MARK);
                    for (k, v) in kv {
                        self.val(k);
                        self.val(v);
                    }
                    self.op(SETITEMS);
                }
            }
            Val::Array { descr, shape, data } => {
                self.ndarray(descr, shape, |p| p.bytes(data));
            }
        }
    }
}

/// The pickle of `v` alone (protocol 3).
#[cfg(test)]
pub fn pickle(v: &Val) -> Vec<u8> {
    let mut p = P(vec![0x80, 3]);
    p.val(v);
    p.op(STOP);
    p.0
}

/// A `.npy` file as `np.save(path, v)` writes a Python object: a 0-d object array whose only
/// element is `v`, pickled. `np.load(path, allow_pickle=True).item()` gives `v` back.
pub fn object_npy(v: &Val) -> Vec<u8> {
    let mut out = crate::sink::npy::header("|O", &[]);
    let mut p = P(vec![0x80, 3]);
    p.ndarray("|O", &[], |p| {
        p.op(EMPTY_LIST);
        p.op(MARK);
        p.val(v);
        p.op(APPENDS);
    });
    p.op(STOP);
    out.extend(p.0);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::source::calvin::pickle::{unpickle, Py};

    fn back(v: &Val) -> Py {
        let b = object_npy(v);
        crate::source::calvin::side::object_npy(std::path::Path::new("t.npy"), b).unwrap()
    }

    #[test]
    fn our_unpickler_reads_what_we_write() {
        let emb: Vec<u8> = [1.5f32, -2.0, 0.25, 8.0]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let v = Val::Dict(vec![
            (
                Val::Str("language".into()),
                Val::Dict(vec![
                    (
                        Val::Str("ann".into()),
                        Val::List(vec![Val::Str("pick up ü".into())]),
                    ),
                    (
                        Val::Str("emb".into()),
                        Val::Array {
                            descr: "<f4".into(),
                            shape: vec![2, 1, 2],
                            data: emb.clone(),
                        },
                    ),
                ]),
            ),
            (
                Val::Str("indx".into()),
                Val::List(vec![Val::Tuple(vec![
                    Val::I64(5),
                    Val::I64(1 << 40),
                    Val::Int(-70000),
                ])]),
            ),
        ]);
        let py = back(&v);
        let ann = py.get("language").and_then(|l| l.get("ann")).unwrap();
        assert_eq!(ann, &Py::List(vec![Py::Str("pick up ü".into())]));
        let Some(Py::Array(a)) = py.get("language").and_then(|l| l.get("emb")) else {
            panic!("no emb array: {py:?}");
        };
        assert_eq!(
            (a.descr.as_str(), &a.shape[..], &a.data),
            ("<f4", &[2, 1, 2][..], &emb)
        );
        assert_eq!(
            py.get("indx").unwrap(),
            &Py::List(vec![Py::List(vec![
                Py::Int(5),
                Py::Int(1 << 40),
                Py::Int(-70000)
            ])])
        );
        // A bare pickle too.
        assert!(unpickle(&pickle(&Val::Int(3))).is_ok());
    }
}
