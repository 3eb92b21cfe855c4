//! `tf.train.Example` in protobuf's wire format, written by hand: the message is four small
//! types (tensorflow/core/example/{example,feature}.proto), so a protobuf crate would add a build
//! step for ~60 lines.
//!
//! ```text
//! Example  { Features features = 1; }
//! Features { map<string, Feature> feature = 1; }   // entry: key = 1, value = 2
//! Feature  { oneof kind { BytesList bytes_list = 1; FloatList float_list = 2; Int64List int64_list = 3; } }
//! BytesList { repeated bytes value = 1; }  FloatList { repeated float value = 1 [packed]; }
//! Int64List { repeated int64 value = 1 [packed]; }
//! ```
//! Map entries are written in key order (protobuf parsers accept any order; sorted makes the
//! bytes reproducible).

/// One feature's values, as TFDS's serializer flattens them (every step's values laid end to end).
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Bytes(Vec<Vec<u8>>),
    Float(Vec<f32>),
    Int(Vec<i64>),
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn varint_len(v: u64) -> usize {
    (64 - (v | 1).leading_zeros() as usize).div_ceil(7)
}

/// Tag of a length-delimited field.
fn tag(out: &mut Vec<u8>, field: u32) {
    varint(out, ((field as u64) << 3) | 2);
}

fn delimited(out: &mut Vec<u8>, field: u32, len: usize) {
    tag(out, field);
    varint(out, len as u64);
}

impl Value {
    /// The `XList` message's length (its one repeated field).
    fn list_len(&self) -> usize {
        match self {
            Value::Bytes(v) => v
                .iter()
                .map(|b| 1 + varint_len(b.len() as u64) + b.len())
                .sum(),
            Value::Float(v) if v.is_empty() => 0,
            Value::Float(v) => 1 + varint_len(4 * v.len() as u64) + 4 * v.len(),
            Value::Int(v) if v.is_empty() => 0,
            Value::Int(v) => {
                let n: usize = v.iter().map(|&x| varint_len(x as u64)).sum();
                1 + varint_len(n as u64) + n
            }
        }
    }

    /// The `Feature` message's length.
    fn feature_len(&self) -> usize {
        let l = self.list_len();
        1 + varint_len(l as u64) + l
    }

    fn write_feature(&self, out: &mut Vec<u8>) {
        let (field, l) = match self {
            Value::Bytes(_) => (1, self.list_len()),
            Value::Float(_) => (2, self.list_len()),
            Value::Int(_) => (3, self.list_len()),
        };
        delimited(out, field, l);
        match self {
            Value::Bytes(v) => {
                for b in v {
                    delimited(out, 1, b.len());
                    out.extend_from_slice(b);
                }
            }
            Value::Float(v) if !v.is_empty() => {
                delimited(out, 1, 4 * v.len());
                for x in v {
                    out.extend_from_slice(&x.to_le_bytes());
                }
            }
            Value::Int(v) if !v.is_empty() => {
                let n: usize = v.iter().map(|&x| varint_len(x as u64)).sum();
                delimited(out, 1, n);
                for &x in v {
                    // int64: negative values as their two's complement (10 bytes), as protobuf does
                    varint(out, x as u64);
                }
            }
            _ => {}
        }
    }
}

/// A serialized `tf.train.Example` of `features` (sorted by key here).
pub fn encode(features: &mut [(String, Value)]) -> Vec<u8> {
    features.sort_by(|a, b| a.0.cmp(&b.0));
    let entry_len = |(k, v): &(String, Value)| {
        let f = v.feature_len();
        1 + varint_len(k.len() as u64) + k.len() + 1 + varint_len(f as u64) + f
    };
    let features_len: usize = features
        .iter()
        .map(|e| {
            let l = entry_len(e);
            1 + varint_len(l as u64) + l
        })
        .sum();
    let mut out = Vec::with_capacity(1 + varint_len(features_len as u64) + features_len);
    delimited(&mut out, 1, features_len);
    for e in features.iter() {
        delimited(&mut out, 1, entry_len(e));
        delimited(&mut out, 1, e.0.len());
        out.extend_from_slice(e.0.as_bytes());
        delimited(&mut out, 2, e.1.feature_len());
        e.1.write_feature(&mut out);
    }
    debug_assert_eq!(out.capacity(), out.len());
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn varints_are_protobufs() {
        for (v, want) in [
            (0u64, vec![0u8]),
            (1, vec![1]),
            (127, vec![127]),
            (128, vec![0x80, 1]),
            (300, vec![0xac, 2]),
            (
                u64::MAX,
                vec![0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 1],
            ),
        ] {
            let mut b = Vec::new();
            varint(&mut b, v);
            assert_eq!(b, want, "{v}");
            assert_eq!(varint_len(v), want.len(), "{v}");
        }
    }

    /// The bytes protobuf's Python runtime writes for
    /// `Example(features=Features(feature={"a": Feature(int64_list=Int64List(value=[1, -1])),
    /// "b": Feature(float_list=FloatList(value=[1.5])), "c": Feature(bytes_list=BytesList(value=[b"hi"]))}))`
    /// (`SerializeToString(deterministic=True)`, which sorts map keys).
    #[test]
    fn an_example_is_byte_for_byte_protobufs() {
        let mut f = vec![
            ("c".to_string(), Value::Bytes(vec![b"hi".to_vec()])),
            ("a".to_string(), Value::Int(vec![1, -1])),
            ("b".to_string(), Value::Float(vec![1.5])),
        ];
        let got = encode(&mut f);
        let want = "0a320a140a0161120f1a0d0a0b01ffffffffffffffffff010a0d0a0162120812060a040000c03f\
                    0a0b0a016312060a040a026869";
        assert_eq!(hex(&got), want);
    }

    fn hex(b: &[u8]) -> String {
        b.iter().map(|x| format!("{x:02x}")).collect()
    }
}
