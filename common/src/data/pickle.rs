//! numpy arrays out of Python pickles, without Python: a restricted pickle machine that knows the
//! opcodes `pickle.dump(numpy_array)` writes (protocols 2 to 5, numpy 1 and 2) and builds nothing but
//! tuples, lists, numbers, strings, bytes and the array itself. Any other global (a class, a function)
//! is refused by name, so a hostile file cannot run code; it only fails to read.
//!
//! What numpy writes: protocol 2–4 `numpy.core.multiarray._reconstruct(ndarray, (0,), b'b')` (numpy ≥ 2:
//! `numpy._core.multiarray`) then BUILD with `(1, shape, dtype, is_fortran, raw bytes)`, the dtype itself
//! `numpy.dtype(code, False, True)` with BUILD state `(3, byte order, …)`; protocol 5
//! `numpy.core.numeric._frombuffer(buffer, dtype, shape, order)`. Protocol 2 carries the raw bytes as
//! `_codecs.encode(text, 'latin1')`.

use std::collections::HashMap;

#[derive(Debug, thiserror::Error)]
pub enum PickleError {
    #[error("byte {at}: {what}")]
    Malformed { at: usize, what: String },
    #[error("not a numpy array: {0}")]
    NotAnArray(String),
}

/// An array's element type: numpy's kind ('i', 'u', 'f', 'b') and size in bytes, and its byte order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Dtype {
    pub kind: char,
    pub size: usize,
    pub big_endian: bool,
}

/// A numpy array as the pickle holds it: C- or Fortran-ordered raw bytes.
#[derive(Clone, Debug, PartialEq)]
pub struct NdArray {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub fortran: bool,
    pub data: Vec<u8>,
}

impl NdArray {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The elements as f64, in C (row-major) order: integers of 1 to 8 bytes, booleans and floats of 4
    /// or 8 bytes (integers beyond 2^53 lose their low bits).
    pub fn to_f64(&self) -> Result<Vec<f64>, PickleError> {
        let (kind, size) = (self.dtype.kind, self.dtype.size);
        let bad = || PickleError::NotAnArray(format!("an array of numpy type {kind}{size}"));
        if !matches!(
            (kind, size),
            ('i' | 'u', 1 | 2 | 4 | 8) | ('f', 4 | 8) | ('b', 1)
        ) {
            return Err(bad());
        }
        if self.data.len() != self.len() * size {
            return Err(PickleError::NotAnArray(format!(
                "{} bytes of data for {} elements of {size} bytes",
                self.data.len(),
                self.len()
            )));
        }
        let value = |chunk: &[u8]| -> f64 {
            let mut b = [0u8; 8];
            b[..size].copy_from_slice(chunk);
            if self.dtype.big_endian {
                b[..size].reverse();
            }
            let bits = u64::from_le_bytes(b);
            match (kind, size) {
                ('f', 4) => f32::from_bits(bits as u32) as f64,
                ('f', 8) => f64::from_bits(bits),
                ('u' | 'b', _) => bits as f64,
                // Sign-extend from `size` bytes.
                _ => ((bits << (64 - 8 * size)) as i64 >> (64 - 8 * size)) as f64,
            }
        };
        let values: Vec<f64> = self.data.chunks_exact(size).map(value).collect();
        if !self.fortran || self.shape.len() < 2 {
            return Ok(values);
        }
        // Fortran order: the first index varies fastest; reorder to C order.
        let mut out = vec![0.0; values.len()];
        let dims = &self.shape;
        for (f, &v) in values.iter().enumerate() {
            let (mut rest, mut c, mut stride) = (f, 0, 1);
            let mut index = vec![0; dims.len()];
            for (d, &n) in dims.iter().enumerate() {
                index[d] = rest % n;
                rest /= n;
            }
            for d in (0..dims.len()).rev() {
                c += index[d] * stride;
                stride *= dims[d];
            }
            out[c] = v;
        }
        Ok(out)
    }

    /// The elements as integers: an integer array's, or a float array's whose every element is whole.
    pub fn to_i64(&self) -> Result<Vec<i64>, PickleError> {
        let values = self.to_f64()?;
        if let Some(v) = values.iter().find(|v| v.fract() != 0.0) {
            return Err(PickleError::NotAnArray(format!(
                "an element {v} where whole numbers were expected"
            )));
        }
        Ok(values.into_iter().map(|v| v as i64).collect())
    }
}

#[derive(Clone, Debug)]
enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    Global(String, String),
    Dtype(Dtype),
    /// `_reconstruct`'s empty array, waiting for its BUILD state.
    Pending,
    Array(NdArray),
    Mark,
}

/// What a pickle holds at its end: an array, or a list of numbers (as some scripts pickle labels).
#[derive(Clone, Debug, PartialEq)]
pub enum Pickled {
    Array(NdArray),
    Numbers(Vec<f64>),
}

impl Pickled {
    pub fn to_f64(&self) -> Result<Vec<f64>, PickleError> {
        match self {
            Pickled::Array(a) => a.to_f64(),
            Pickled::Numbers(v) => Ok(v.clone()),
        }
    }

    /// The shape: an array's, or a list's length.
    pub fn shape(&self) -> Vec<usize> {
        match self {
            Pickled::Array(a) => a.shape.clone(),
            Pickled::Numbers(v) => vec![v.len()],
        }
    }
}

/// Reads the one numpy array (or list of numbers) a pickle holds.
pub fn read(bytes: &[u8]) -> Result<Pickled, PickleError> {
    Machine::default().run(bytes)
}

#[derive(Default)]
struct Machine {
    stack: Vec<Value>,
    memo: HashMap<u32, Value>,
}

fn dtype_of(code: &str) -> Option<Dtype> {
    let (order, rest) = match code.chars().next()? {
        c @ ('<' | '>' | '|' | '=') => (Some(c), &code[1..]),
        _ => (None, code),
    };
    let kind = rest.chars().next()?;
    let size: usize = if rest.len() == 1 {
        match kind {
            'b' | '?' => 1,
            _ => return None,
        }
    } else {
        rest[1..].parse().ok()?
    };
    let kind = if kind == '?' { 'b' } else { kind };
    Some(Dtype {
        kind,
        size,
        big_endian: order == Some('>'),
    })
}

fn malformed(at: usize, what: String) -> PickleError {
    PickleError::Malformed { at, what }
}

/// A little-endian unsigned integer of up to 8 bytes.
fn le(s: &[u8]) -> u64 {
    let mut x = [0u8; 8];
    x[..s.len()].copy_from_slice(s);
    u64::from_le_bytes(x)
}

/// The pickle's bytes and the reading position.
struct Cursor<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.b.len())
            .ok_or_else(|| {
                malformed(self.at, "the file ends inside an opcode's argument".into())
            })?;
        let s = &self.b[self.at..end];
        self.at = end;
        Ok(s)
    }

    /// The length argument of a string or bytes opcode: 1 byte for `short`, 4 for `long`, else 8.
    fn length(&mut self, op: u8, short: u8, long: u8) -> Result<usize, PickleError> {
        Ok(match op {
            o if o == short => self.take(1)?[0] as usize,
            o if o == long => le(self.take(4)?) as usize,
            _ => le(self.take(8)?) as usize,
        })
    }

    /// One newline-terminated line (protocol 2's GLOBAL).
    fn line(&mut self) -> Result<String, PickleError> {
        let start = self.at;
        let end = self.b[start..]
            .iter()
            .position(|&x| x == b'\n')
            .ok_or_else(|| malformed(start, "an unfinished GLOBAL".into()))?;
        self.at = start + end + 1;
        Ok(String::from_utf8_lossy(&self.b[start..start + end]).into_owned())
    }
}

impl Machine {
    fn run(mut self, b: &[u8]) -> Result<Pickled, PickleError> {
        let mut c = Cursor { b, at: 0 };
        loop {
            let op_at = c.at;
            let op = c.take(1)?[0];
            let handled = self.data_op(op, op_at, &mut c)?
                || self.memo_op(op, op_at, &mut c)?
                || self.structure_op(op, op_at)?;
            if handled {
                continue;
            }
            return match op {
                0x2e => self.finish(op_at),
                _ => Err(malformed(
                    op_at,
                    format!("opcode 0x{op:02x}, which a pickled numpy array does not use"),
                )),
            };
        }
    }

    /// Opcodes that push a value read from the stream (strings, bytes, numbers, globals) or only
    /// frame it; false for any other opcode.
    fn data_op(&mut self, op: u8, op_at: usize, c: &mut Cursor) -> Result<bool, PickleError> {
        let v = match op {
            0x80 => {
                let p = c.take(1)?[0];
                if !(2..=5).contains(&p) {
                    return Err(malformed(
                        op_at,
                        format!("pickle protocol {p}: expected 2 to 5"),
                    ));
                }
                return Ok(true);
            }
            0x95 => {
                c.take(8)?; // FRAME: a grouping hint
                return Ok(true);
            }
            // SHORT_BINUNICODE, BINUNICODE, BINUNICODE8
            0x8c | 0x58 | 0x8d => {
                let n = c.length(op, 0x8c, 0x58)?;
                let s = std::str::from_utf8(c.take(n)?)
                    .map_err(|_| malformed(op_at, "a string that is not UTF-8".into()))?;
                Value::Str(s.to_string())
            }
            // SHORT_BINBYTES, BINBYTES, BINBYTES8, BYTEARRAY8
            0x43 | 0x42 | 0x8e | 0x96 => {
                let n = c.length(op, 0x43, 0x42)?;
                Value::Bytes(c.take(n)?.to_vec())
            }
            0x4b => Value::Int(c.take(1)?[0] as i64),
            0x4d => Value::Int(le(c.take(2)?) as i64),
            0x4a => Value::Int(i32::from_le_bytes(c.take(4)?.try_into().unwrap()) as i64),
            // LONG1: a little-endian two's complement integer of n bytes (n ≤ 8 here)
            0x8a => {
                let n = c.take(1)?[0] as usize;
                if n > 8 {
                    return Err(malformed(op_at, "an integer of more than 64 bits".into()));
                }
                let raw = le(c.take(n)?);
                Value::Int(if n == 0 {
                    0
                } else {
                    ((raw << (64 - 8 * n)) as i64) >> (64 - 8 * n)
                })
            }
            // BINFLOAT: a big-endian f64
            0x47 => Value::Float(f64::from_be_bytes(c.take(8)?.try_into().unwrap())),
            0x4e => Value::None,
            0x88 => Value::Bool(true),
            0x89 => Value::Bool(false),
            0x93 => {
                let name = self.pop_str(op_at)?;
                let module = self.pop_str(op_at)?;
                Value::Global(module, name)
            }
            // GLOBAL "module\nname\n"
            0x63 => {
                let module = c.line()?;
                Value::Global(module, c.line()?)
            }
            _ => return Ok(false),
        };
        self.stack.push(v);
        Ok(true)
    }

    /// The memo's opcodes (MEMOIZE, BINPUT, LONG_BINPUT, BINGET, LONG_BINGET); false for others.
    fn memo_op(&mut self, op: u8, op_at: usize, c: &mut Cursor) -> Result<bool, PickleError> {
        match op {
            0x94 => {
                let top = self.top(op_at)?.clone();
                let k = self.memo.len() as u32;
                self.memo.insert(k, top);
            }
            0x71 | 0x72 => {
                let k = if op == 0x71 {
                    c.take(1)?[0] as u32
                } else {
                    le(c.take(4)?) as u32
                };
                let top = self.top(op_at)?.clone();
                self.memo.insert(k, top);
            }
            0x68 | 0x6a => {
                let k = if op == 0x68 {
                    c.take(1)?[0] as u32
                } else {
                    le(c.take(4)?) as u32
                };
                let v = self
                    .memo
                    .get(&k)
                    .ok_or_else(|| malformed(op_at, format!("memo {k} was never stored")))?
                    .clone();
                self.stack.push(v);
            }
            _ => return Ok(false),
        }
        Ok(true)
    }

    /// Opcodes that build from the stack: marks, tuples, lists, REDUCE and BUILD; false for others.
    fn structure_op(&mut self, op: u8, op_at: usize) -> Result<bool, PickleError> {
        match op {
            0x28 => self.stack.push(Value::Mark),
            0x29 => self.stack.push(Value::Tuple(vec![])),
            0x5d => self.stack.push(Value::List(vec![])),
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                if self.stack.len() < n {
                    return Err(malformed(
                        op_at,
                        "a tuple of more items than the stack holds".into(),
                    ));
                }
                let items = self.stack.split_off(self.stack.len() - n);
                self.stack.push(Value::Tuple(items));
            }
            0x74 => {
                let items = self.since_mark(op_at)?;
                self.stack.push(Value::Tuple(items));
            }
            // APPENDS, APPEND
            0x65 | 0x61 => {
                let items = if op == 0x65 {
                    self.since_mark(op_at)?
                } else {
                    vec![self.pop(op_at)?]
                };
                match self.stack.last_mut() {
                    Some(Value::List(l)) => l.extend(items),
                    _ => {
                        return Err(malformed(
                            op_at,
                            "APPEND to something that is not a list".into(),
                        ));
                    }
                }
            }
            0x52 => {
                let args = self.pop(op_at)?;
                let callable = self.pop(op_at)?;
                let v = reduce(callable, args).map_err(|w| malformed(op_at, w))?;
                self.stack.push(v);
            }
            0x62 => {
                let state = self.pop(op_at)?;
                let target = self.pop(op_at)?;
                let v = build(target, state).map_err(|w| malformed(op_at, w))?;
                self.stack.push(v);
            }
            _ => return Ok(false),
        }
        Ok(true)
    }

    /// STOP: the value on top is the pickle's, an array or a list of numbers.
    fn finish(&mut self, op_at: usize) -> Result<Pickled, PickleError> {
        match self.stack.pop() {
            Some(Value::Array(a)) => Ok(Pickled::Array(a)),
            Some(Value::List(items)) => items
                .iter()
                .map(|v| match v {
                    Value::Int(i) => Ok(*i as f64),
                    Value::Float(f) => Ok(*f),
                    Value::Bool(b) => Ok(*b as u8 as f64),
                    _ => Err(PickleError::NotAnArray(
                        "a list of other things than numbers".into(),
                    )),
                })
                .collect::<Result<Vec<f64>, _>>()
                .map(Pickled::Numbers),
            Some(other) => Err(PickleError::NotAnArray(describe(&other))),
            None => Err(malformed(op_at, "STOP on an empty stack".into())),
        }
    }

    fn top(&self, at: usize) -> Result<&Value, PickleError> {
        self.stack.last().ok_or(PickleError::Malformed {
            at,
            what: "an empty stack".into(),
        })
    }

    fn pop(&mut self, at: usize) -> Result<Value, PickleError> {
        match self.stack.pop() {
            Some(Value::Mark) | None => Err(PickleError::Malformed {
                at,
                what: "an opcode that needs more on the stack".into(),
            }),
            Some(v) => Ok(v),
        }
    }

    fn pop_str(&mut self, at: usize) -> Result<String, PickleError> {
        match self.pop(at)? {
            Value::Str(s) => Ok(s),
            _ => Err(PickleError::Malformed {
                at,
                what: "a global's name that is not a string".into(),
            }),
        }
    }

    fn since_mark(&mut self, at: usize) -> Result<Vec<Value>, PickleError> {
        let m = self
            .stack
            .iter()
            .rposition(|v| matches!(v, Value::Mark))
            .ok_or(PickleError::Malformed {
                at,
                what: "no MARK before it".into(),
            })?;
        let items = self.stack.split_off(m + 1);
        self.stack.pop();
        Ok(items)
    }
}

fn describe(v: &Value) -> String {
    match v {
        Value::Global(m, n) => format!("{m}.{n}"),
        Value::Tuple(_) => "a tuple".into(),
        Value::Str(_) => "a string".into(),
        Value::Int(_) => "a number".into(),
        _ => "something other than an array".into(),
    }
}

fn is_numpy(module: &str, names: &[&str]) -> bool {
    names
        .iter()
        .any(|n| module == format!("numpy.core.{n}") || module == format!("numpy._core.{n}"))
}

/// The few calls a pickled array makes; every other global is refused by name.
fn reduce(callable: Value, args: Value) -> Result<Value, String> {
    let Value::Global(module, name) = callable else {
        return Err("REDUCE of something that is not a global".into());
    };
    let Value::Tuple(args) = args else {
        return Err(format!(
            "{module}.{name} called without a tuple of arguments"
        ));
    };
    match (module.as_str(), name.as_str()) {
        (m, "_reconstruct") if is_numpy(m, &["multiarray"]) => Ok(Value::Pending),
        ("numpy", "dtype") => match args.first() {
            Some(Value::Str(code)) => dtype_of(code)
                .map(Value::Dtype)
                .ok_or_else(|| format!("numpy type {code:?}, which prc does not read")),
            _ => Err("numpy.dtype without a type code".into()),
        },
        ("_codecs", "encode") => match args.as_slice() {
            [Value::Str(text), Value::Str(codec)] if codec == "latin1" || codec == "latin-1" => {
                text.chars()
                    .map(|c| {
                        u8::try_from(c as u32).map_err(|_| "a latin-1 text beyond one byte".into())
                    })
                    .collect::<Result<Vec<u8>, String>>()
                    .map(Value::Bytes)
            }
            _ => Err("_codecs.encode of something other than latin-1 text".into()),
        },
        (m, "_frombuffer") if is_numpy(m, &["numeric"]) => match args.as_slice() {
            [
                Value::Bytes(data),
                Value::Dtype(dtype),
                Value::Tuple(shape),
                Value::Str(order),
            ] => Ok(Value::Array(NdArray {
                dtype: dtype.clone(),
                shape: dims(shape)?,
                fortran: order == "F",
                data: data.clone(),
            })),
            _ => Err(
                "numpy _frombuffer with arguments other than (bytes, dtype, shape, order)".into(),
            ),
        },
        _ => Err(format!(
            "the global {module}.{name}, which a pickled numpy array does not call"
        )),
    }
}

fn dims(shape: &[Value]) -> Result<Vec<usize>, String> {
    shape
        .iter()
        .map(|d| match d {
            Value::Int(n) if *n >= 0 => Ok(*n as usize),
            _ => Err("an array shape that is not a tuple of sizes".to_string()),
        })
        .collect()
}

fn build(target: Value, state: Value) -> Result<Value, String> {
    let Value::Tuple(state) = state else {
        return Err("BUILD with a state that is not a tuple".into());
    };
    match target {
        Value::Dtype(mut d) => {
            // (3, byte order, …)
            if let Some(Value::Str(order)) = state.get(1) {
                d.big_endian = order == ">";
            }
            Ok(Value::Dtype(d))
        }
        Value::Pending => match state.as_slice() {
            [
                Value::Int(_),
                Value::Tuple(shape),
                Value::Dtype(dtype),
                Value::Bool(fortran),
                data,
            ] => {
                let data = match data {
                    Value::Bytes(b) => b.clone(),
                    Value::Str(s) => s
                        .chars()
                        .map(|c| u8::try_from(c as u32).map_err(|_| "array text beyond one byte"))
                        .collect::<Result<Vec<u8>, &str>>()?,
                    _ => return Err("an array state without its data".into()),
                };
                Ok(Value::Array(NdArray {
                    dtype: dtype.clone(),
                    shape: dims(shape)?,
                    fortran: *fortran,
                    data,
                }))
            }
            _ => Err("an array state other than (version, shape, dtype, is_fortran, data)".into()),
        },
        other => Err(format!("BUILD of {}", describe(&other))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(s: &str) -> Vec<u8> {
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
            .collect()
    }

    /// Written by numpy 1.26.4 on Python 3.11.7: `pickle.dumps(np.array([3, -1, 70000],
    /// dtype=np.int64), protocol=4)`, the layout of Uni-RLHF's label files.
    const NUMPY1_INT64: &str = "800495a0000000000000008c156e756d70792e636f72652e6d756c74696172726179948c0c5f7265636f6e7374727563749493948c056e756d7079948c076e6461727261799493944b0085944301629487945294284b014b03859468038c0564747970659493948c02693894898887945294284b038c013c944e4e4e4affffffff4affffffff4b007494628943180300000000000000ffffffffffffffff7011010000000000947494622e";
    /// `np.array([[1.0, 0.0], [0.5, 0.5]])`, protocol 4: the scripted labels' one-hot rows.
    const NUMPY1_F64_2D: &str = "800495aa000000000000008c156e756d70792e636f72652e6d756c74696172726179948c0c5f7265636f6e7374727563749493948c056e756d7079948c076e6461727261799493944b0085944301629487945294284b014b024b02869468038c0564747970659493948c02663894898887945294284b038c013c944e4e4e4affffffff4affffffff4b00749462894320000000000000f03f0000000000000000000000000000e03f000000000000e03f947494622e";
    /// `np.array([5, 6], dtype=np.int32)`, protocol 2 (GLOBAL, BINPUT, the data as latin-1 text).
    const NUMPY1_I32_PROTOCOL_2: &str = "8002636e756d70792e636f72652e6d756c746961727261790a5f7265636f6e7374727563740a7100636e756d70790a6e6461727261790a71014b00857102635f636f646563730a656e636f64650a7103580100000062710458060000006c6174696e317105867106527107877108527109284b014b0285710a636e756d70790a64747970650a710b58020000006934710c898887710d52710e284b0358010000003c710f4e4e4e4affffffff4affffffff4b00747110628968035808000000050000000600000071116805867112527113747114622e";

    fn array(h: &str) -> NdArray {
        match read(&hex(h)).unwrap() {
            Pickled::Array(a) => a,
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn numpy_arrays_of_each_protocol_read_as_numpy_wrote_them() {
        let a = array(NUMPY1_INT64);
        let int64 = Dtype {
            kind: 'i',
            size: 8,
            big_endian: false,
        };
        assert_eq!((a.dtype.clone(), a.shape.clone()), (int64, vec![3]));
        assert_eq!(a.to_i64().unwrap(), vec![3, -1, 70000]);
        let f = array(NUMPY1_F64_2D);
        assert_eq!(f.shape, vec![2, 2]);
        assert_eq!(f.to_f64().unwrap(), vec![1.0, 0.0, 0.5, 0.5]);
        let p2 = array(NUMPY1_I32_PROTOCOL_2);
        assert_eq!((p2.dtype.size, p2.to_i64().unwrap()), (4, vec![5, 6]));
    }

    #[test]
    fn a_fortran_array_reads_in_c_order() {
        let a = NdArray {
            dtype: dtype_of("<i2").unwrap(),
            shape: vec![2, 3],
            fortran: true,
            // Column-major [[1, 2, 3], [4, 5, 6]]: 1 4 2 5 3 6.
            data: [1i16, 4, 2, 5, 3, 6]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
        };
        assert_eq!(a.to_i64().unwrap(), vec![1, 2, 3, 4, 5, 6]);
        let big = NdArray {
            dtype: dtype_of(">u4").unwrap(),
            shape: vec![1],
            fortran: false,
            data: 258u32.to_be_bytes().to_vec(),
        };
        assert_eq!(big.to_i64().unwrap(), vec![258]);
    }

    #[test]
    fn anything_but_an_array_is_refused_without_running_it() {
        // `pickle.dumps(os.system)`-like: a global other than numpy's array calls, then REDUCE.
        let mut evil = vec![0x80, 4];
        for s in ["os", "system"] {
            evil.push(0x8c);
            evil.push(s.len() as u8);
            evil.extend(s.bytes());
        }
        evil.extend([0x93, 0x8c, 2, b'l', b's', 0x85, 0x52, 0x2e]);
        let e = read(&evil).unwrap_err().to_string();
        assert!(e.contains("os.system"), "{e}");
        // A truncated file, an unknown opcode and an empty stack are errors, not panics.
        let b = hex(NUMPY1_INT64);
        for cut in [1, 20, 100, b.len() - 1] {
            assert!(read(&b[..cut]).is_err(), "cut at {cut}");
        }
        assert!(
            read(&[0x80, 4, 0xff])
                .unwrap_err()
                .to_string()
                .contains("0xff")
        );
        assert!(read(&[0x2e]).is_err());
        // A list of numbers (as some scripts pickle labels): [1, 0, -1] by protocol 4.
        let list = [
            0x80, 4, 0x5d, 0x94, 0x28, 0x4b, 1, 0x4b, 0, 0x4a, 0xff, 0xff, 0xff, 0xff, 0x65, 0x2e,
        ];
        assert_eq!(read(&list).unwrap(), Pickled::Numbers(vec![1.0, 0.0, -1.0]));
    }
}
