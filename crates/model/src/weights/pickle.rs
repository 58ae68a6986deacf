//! A small, safe Python pickle reader (protocols 0–5, the opcodes `torch.save`, NumPy and
//! plain Python emit). It never executes anything: globals, calls and object builds are
//! returned as data ([`Value::Global`], [`Value::Call`], [`Value::Build`]) for the caller to
//! interpret.
//!
//! Memo entries are values, not shared references: an object mutated after it was memoised
//! and then fetched again would show its old contents. Neither `torch.save` state dicts nor
//! the LeLaN dataset pickles do that.

use std::fmt;

/// A decoded pickle value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// `None`.
    None,
    /// `True` / `False`.
    Bool(bool),
    /// An integer that fits in i64.
    Int(i64),
    /// A larger integer, little-endian two's complement bytes.
    BigInt(Vec<u8>),
    /// A float.
    Float(f64),
    /// A text string.
    Str(String),
    /// A bytes or bytearray object.
    Bytes(Vec<u8>),
    /// A list.
    List(Vec<Value>),
    /// A tuple.
    Tuple(Vec<Value>),
    /// A dict (also `collections.OrderedDict`), in insertion order.
    Dict(Vec<(Value, Value)>),
    /// A set or frozenset.
    Set(Vec<Value>),
    /// A reference to `module.name`.
    Global {
        /// Module path.
        module: String,
        /// Attribute name.
        name: String,
    },
    /// `callable(*args)` (REDUCE, NEWOBJ).
    Call {
        /// What is called, usually a [`Value::Global`].
        callable: Box<Value>,
        /// The argument tuple.
        args: Box<Value>,
    },
    /// `obj.__setstate__(state)` (BUILD).
    Build {
        /// The object being built.
        object: Box<Value>,
        /// Its state.
        state: Box<Value>,
    },
    /// A persistent id (BINPERSID): for `torch.save`, the storage tuple.
    PersistentId(Box<Value>),
}

impl Value {
    /// The callable's `(module, name)` if this is a call of a global.
    pub fn call_target(&self) -> Option<(&str, &str, &Value)> {
        match self {
            Value::Call { callable, args } => match callable.as_ref() {
                Value::Global { module, name } => Some((module, name, args)),
                _ => None,
            },
            _ => None,
        }
    }

    /// Items of a tuple or list.
    pub fn items(&self) -> Option<&[Value]> {
        match self {
            Value::Tuple(v) | Value::List(v) => Some(v),
            _ => None,
        }
    }

    /// Integer value.
    pub fn as_int(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            Value::Bool(b) => Some(*b as i64),
            _ => None,
        }
    }

    /// String value.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }
}

/// Why a pickle could not be read; `offset` is the byte position of the opcode.
#[derive(Debug, Clone, PartialEq)]
pub struct PickleError {
    /// Byte offset in the pickle stream.
    pub offset: usize,
    /// What went wrong there.
    pub reason: String,
}

impl fmt::Display for PickleError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "pickle byte {}: {}", self.offset, self.reason)
    }
}

impl std::error::Error for PickleError {}

enum Item {
    Mark,
    Value(Value),
}

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    op_start: usize,
    stack: Vec<Item>,
    memo: std::collections::HashMap<u64, Value>,
    /// Values and bytes copied so far by DUP, memo PUT and GET ([`MAX_COPIED_VALUES`],
    /// [`MAX_COPIED_BYTES`]).
    copied: (usize, usize),
}

/// The most values a pickle may copy through DUP and the memo: Python shares those objects,
/// this reader copies them, so a few hundred DUPs of a growing list would otherwise take
/// exponential time and memory. A state dict copies a few per tensor. Each value is an
/// allocation: 2²⁰ of them take about 0.2 s (2²² took 0.7 s on an input the fuzzer found,
/// `fuzz/regressions/pickle/dup_build_slow.pkl`).
const MAX_COPIED_VALUES: usize = 1 << 20;

/// The most bytes (of text, byte strings, big integers) a pickle may copy the same way.
const MAX_COPIED_BYTES: usize = 1 << 26;

/// Values and bytes in `v` (iteratively: no recursion on deep values).
fn weight(v: &Value) -> (usize, usize) {
    let (mut values, mut bytes) = (0, 0);
    let mut todo = vec![v];
    while let Some(v) = todo.pop() {
        values += 1;
        match v {
            Value::BigInt(b) | Value::Bytes(b) => bytes += b.len(),
            Value::Str(t) => bytes += t.len(),
            Value::Global { module, name } => bytes += module.len() + name.len(),
            Value::List(items) | Value::Tuple(items) | Value::Set(items) => todo.extend(items),
            Value::Dict(pairs) => todo.extend(pairs.iter().flat_map(|(k, v)| [k, v])),
            Value::Call { callable, args } => todo.extend([&**callable, &**args]),
            Value::Build { object, state } => todo.extend([&**object, &**state]),
            Value::PersistentId(v) => todo.push(v),
            Value::None | Value::Bool(_) | Value::Int(_) | Value::Float(_) => {}
        }
    }
    (values, bytes)
}

/// Decodes one pickle from `data` (trailing bytes after STOP are ignored).
pub fn parse(data: &[u8]) -> Result<Value, PickleError> {
    let mut m = Machine {
        data,
        pos: 0,
        op_start: 0,
        stack: Vec::new(),
        memo: Default::default(),
        copied: (0, 0),
    };
    m.run()
}

impl<'a> Machine<'a> {
    fn err<T>(&self, reason: impl Into<String>) -> Result<T, PickleError> {
        Err(PickleError {
            offset: self.op_start,
            reason: reason.into(),
        })
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        // `n` comes from the stream: compare without adding, which could overflow.
        if n > self.data.len() - self.pos {
            return self.err(format!(
                "needs {n} more bytes, stream ends at byte {}",
                self.data.len()
            ));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16, PickleError> {
        Ok(u16::from_le_bytes(
            self.take(2)?.try_into().unwrap_or_default(),
        ))
    }
    fn u32(&mut self) -> Result<u32, PickleError> {
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().unwrap_or_default(),
        ))
    }
    fn u64(&mut self) -> Result<u64, PickleError> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().unwrap_or_default(),
        ))
    }
    fn line(&mut self) -> Result<&'a str, PickleError> {
        let rest = &self.data[self.pos..];
        let Some(end) = rest.iter().position(|&b| b == b'\n') else {
            return self.err("unterminated text line");
        };
        self.pos += end + 1;
        match std::str::from_utf8(&rest[..end]) {
            Ok(s) => Ok(s),
            Err(_) => self.err("text line is not UTF-8"),
        }
    }
    fn utf8(&mut self, n: usize) -> Result<Value, PickleError> {
        let bytes = self.take(n)?;
        match std::str::from_utf8(bytes) {
            Ok(s) => Ok(Value::Str(s.to_owned())),
            Err(_) => self.err("string is not UTF-8"),
        }
    }
    fn len(&mut self, n: u64) -> Result<usize, PickleError> {
        usize::try_from(n).or_else(|_| self.err(format!("length {n} too large")))
    }

    fn push(&mut self, v: Value) {
        self.stack.push(Item::Value(v));
    }

    fn pop(&mut self) -> Result<Value, PickleError> {
        match self.stack.pop() {
            Some(Item::Value(v)) => Ok(v),
            Some(Item::Mark) => self.err("unexpected MARK on the stack"),
            None => self.err("stack underflow"),
        }
    }

    fn top(&mut self) -> Result<&mut Value, PickleError> {
        let offset = self.op_start;
        match self.stack.last_mut() {
            Some(Item::Value(v)) => Ok(v),
            _ => Err(PickleError {
                offset,
                reason: "no object on the stack".into(),
            }),
        }
    }

    fn pop_mark(&mut self) -> Result<Vec<Value>, PickleError> {
        let mut items = Vec::new();
        loop {
            match self.stack.pop() {
                Some(Item::Mark) => break,
                Some(Item::Value(v)) => items.push(v),
                None => return self.err("MARK not found"),
            }
        }
        items.reverse();
        Ok(items)
    }

    /// Counts a copy of `v` against [`MAX_COPIED_VALUES`] and [`MAX_COPIED_BYTES`].
    fn charge(&mut self, v: &Value) -> Result<(), PickleError> {
        let (values, bytes) = weight(v);
        self.copied = (
            self.copied.0.saturating_add(values),
            self.copied.1.saturating_add(bytes),
        );
        if self.copied.0 > MAX_COPIED_VALUES || self.copied.1 > MAX_COPIED_BYTES {
            return self.err(format!(
                "the pickle copies more than {MAX_COPIED_VALUES} values or {MAX_COPIED_BYTES} bytes through DUP and the memo"
            ));
        }
        Ok(())
    }

    fn memo_get(&mut self, key: u64) -> Result<Value, PickleError> {
        let Some(v) = self.memo.get(&key) else {
            return self.err(format!("memo key {key} was never stored"));
        };
        let v = v.clone();
        self.charge(&v)?;
        Ok(v)
    }

    fn memo_put(&mut self, key: u64) -> Result<(), PickleError> {
        let offset = self.op_start;
        match self.stack.last() {
            Some(Item::Value(v)) => {
                let v = v.clone();
                self.charge(&v)?;
                self.memo.insert(key, v);
                Ok(())
            }
            _ => Err(PickleError {
                offset,
                reason: "memo put with no object".into(),
            }),
        }
    }

    fn set_items(&mut self, pairs: Vec<Value>) -> Result<(), PickleError> {
        if !pairs.len().is_multiple_of(2) {
            return self.err("odd number of items for a dict");
        }
        let offset = self.op_start;
        let target = self.top()?;
        let Value::Dict(entries) = target else {
            return Err(PickleError {
                offset,
                reason: "SETITEM(S) on an object that is not a dict".into(),
            });
        };
        let mut it = pairs.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            if let Some(slot) = entries.iter_mut().find(|(key, _)| *key == k) {
                slot.1 = v;
            } else {
                entries.push((k, v));
            }
        }
        Ok(())
    }

    fn append(&mut self, items: Vec<Value>) -> Result<(), PickleError> {
        let offset = self.op_start;
        match self.top()? {
            Value::List(list) => {
                list.extend(items);
                Ok(())
            }
            Value::Set(set) => {
                set.extend(items);
                Ok(())
            }
            _ => Err(PickleError {
                offset,
                reason: "APPEND(S) on an object that is not a list".into(),
            }),
        }
    }

    fn call(callable: Value, args: Value) -> Value {
        // Containers rebuilt by calls become plain containers so SETITEMS/APPENDS work.
        if let Value::Global { module, name } = &callable {
            let empty_args = matches!(&args, Value::Tuple(a) if a.is_empty());
            match (module.as_str(), name.as_str()) {
                ("collections", "OrderedDict") | ("builtins", "dict") | ("__builtin__", "dict")
                    if empty_args =>
                {
                    return Value::Dict(Vec::new());
                }
                ("builtins", "list") | ("__builtin__", "list") if empty_args => {
                    return Value::List(Vec::new());
                }
                ("builtins", "set") | ("__builtin__", "set") if empty_args => {
                    return Value::Set(Vec::new());
                }
                ("_codecs", "encode") => {
                    // Protocol-2 bytes: _codecs.encode(latin-1 text, "latin1").
                    if let Value::Tuple(a) = &args
                        && let Some(Value::Str(text)) = a.first()
                    {
                        return Value::Bytes(text.chars().map(|c| c as u32 as u8).collect());
                    }
                }
                _ => {}
            }
        }
        Value::Call {
            callable: Box::new(callable),
            args: Box::new(args),
        }
    }

    fn run(&mut self) -> Result<Value, PickleError> {
        loop {
            self.op_start = self.pos;
            let op = self.u8()?;
            match op {
                0x80 => {
                    let proto = self.u8()?;
                    if proto > 5 {
                        return self.err(format!("pickle protocol {proto} is newer than 5"));
                    }
                }
                0x95 => {
                    self.u64()?; // FRAME length: frames are only a buffering hint.
                }
                b'.' => return self.pop(),
                b'(' => self.stack.push(Item::Mark),
                b'N' => self.push(Value::None),
                0x88 => self.push(Value::Bool(true)),
                0x89 => self.push(Value::Bool(false)),
                b'J' => {
                    let v = self.u32()? as i32 as i64;
                    self.push(Value::Int(v))
                }
                b'K' => {
                    let v = self.u8()? as i64;
                    self.push(Value::Int(v))
                }
                b'M' => {
                    let v = self.u16()? as i64;
                    self.push(Value::Int(v))
                }
                0x8a | 0x8b => {
                    let n = if op == 0x8a {
                        self.u8()? as u64
                    } else {
                        self.u32()? as u64
                    };
                    let n = self.len(n)?;
                    let bytes = self.take(n)?;
                    let v = if n <= 8 {
                        let mut buf = [if bytes.last().is_some_and(|b| b & 0x80 != 0) {
                            0xff
                        } else {
                            0
                        }; 8];
                        buf[..n].copy_from_slice(bytes);
                        Value::Int(i64::from_le_bytes(buf))
                    } else {
                        Value::BigInt(bytes.to_vec())
                    };
                    self.push(v)
                }
                b'I' => {
                    let line = self.line()?;
                    let v = match line {
                        "00" => Value::Bool(false),
                        "01" => Value::Bool(true),
                        s => match s.parse::<i64>() {
                            Ok(i) => Value::Int(i),
                            Err(_) => return self.err(format!("bad INT {s:?}")),
                        },
                    };
                    self.push(v)
                }
                b'L' => {
                    let line = self.line()?.trim_end_matches('L');
                    match line.parse::<i64>() {
                        Ok(i) => self.push(Value::Int(i)),
                        Err(_) => return self.err(format!("bad LONG {line:?}")),
                    }
                }
                b'F' => {
                    let line = self.line()?;
                    match line.parse::<f64>() {
                        Ok(f) => self.push(Value::Float(f)),
                        Err(_) => return self.err(format!("bad FLOAT {line:?}")),
                    }
                }
                b'G' => {
                    let v = f64::from_be_bytes(self.take(8)?.try_into().unwrap_or_default());
                    self.push(Value::Float(v))
                }
                b'X' => {
                    let n = self.u32()? as u64;
                    let n = self.len(n)?;
                    let v = self.utf8(n)?;
                    self.push(v)
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let v = self.utf8(n)?;
                    self.push(v)
                }
                0x8d => {
                    let n = self.u64()?;
                    let n = self.len(n)?;
                    let v = self.utf8(n)?;
                    self.push(v)
                }
                b'V' => {
                    let line = self.line()?.to_owned();
                    self.push(Value::Str(line))
                }
                b'S' => {
                    let line = self.line()?;
                    let text = line.trim_matches(|c| c == '\'' || c == '"').to_owned();
                    self.push(Value::Str(text))
                }
                b'U' | b'T' => {
                    let n = if op == b'U' {
                        self.u8()? as u64
                    } else {
                        self.u32()? as u64
                    };
                    let n = self.len(n)?;
                    // Python 2 str: bytes; decoded as latin-1 text as Python 3 does by default.
                    let text = self.take(n)?.iter().map(|&b| b as char).collect();
                    self.push(Value::Str(text))
                }
                b'C' | b'B' | 0x8e | 0x96 => {
                    let n = match op {
                        b'C' => self.u8()? as u64,
                        b'B' => self.u32()? as u64,
                        _ => self.u64()?,
                    };
                    let n = self.len(n)?;
                    let v = self.take(n)?.to_vec();
                    self.push(Value::Bytes(v))
                }
                0x97 => return self.err("out-of-band buffer (NEXT_BUFFER) is not supported"),
                0x98 => {} // READONLY_BUFFER: no-op on an in-band buffer.
                b']' => self.push(Value::List(Vec::new())),
                b'}' => self.push(Value::Dict(Vec::new())),
                b')' => self.push(Value::Tuple(Vec::new())),
                0x8f => self.push(Value::Set(Vec::new())),
                b'l' => {
                    let items = self.pop_mark()?;
                    self.push(Value::List(items))
                }
                b't' => {
                    let items = self.pop_mark()?;
                    self.push(Value::Tuple(items))
                }
                b'd' => {
                    let items = self.pop_mark()?;
                    self.push(Value::Dict(Vec::new()));
                    self.set_items(items)?;
                }
                0x91 => {
                    let items = self.pop_mark()?;
                    self.push(Value::Set(items))
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop()?);
                    }
                    items.reverse();
                    self.push(Value::Tuple(items))
                }
                b'a' => {
                    let v = self.pop()?;
                    self.append(vec![v])?;
                }
                b'e' | 0x90 => {
                    let items = self.pop_mark()?;
                    self.append(items)?;
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.set_items(vec![k, v])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    self.set_items(items)?;
                }
                b'p' => {
                    let line = self.line()?;
                    match line.parse::<u64>() {
                        Ok(k) => self.memo_put(k)?,
                        Err(_) => return self.err(format!("bad PUT {line:?}")),
                    }
                }
                b'q' => {
                    let k = self.u8()? as u64;
                    self.memo_put(k)?
                }
                b'r' => {
                    let k = self.u32()? as u64;
                    self.memo_put(k)?
                }
                0x94 => {
                    let k = self.memo.len() as u64;
                    self.memo_put(k)?
                }
                b'g' => {
                    let line = self.line()?;
                    match line.parse::<u64>() {
                        Ok(k) => {
                            let v = self.memo_get(k)?;
                            self.push(v)
                        }
                        Err(_) => return self.err(format!("bad GET {line:?}")),
                    }
                }
                b'h' => {
                    let k = self.u8()? as u64;
                    let v = self.memo_get(k)?;
                    self.push(v)
                }
                b'j' => {
                    let k = self.u32()? as u64;
                    let v = self.memo_get(k)?;
                    self.push(v)
                }
                b'c' => {
                    let module = self.line()?.to_owned();
                    let name = self.line()?.to_owned();
                    self.push(Value::Global { module, name })
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    match (module, name) {
                        (Value::Str(module), Value::Str(name)) => {
                            self.push(Value::Global { module, name })
                        }
                        _ => return self.err("STACK_GLOBAL needs two strings"),
                    }
                }
                b'R' => {
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    self.push(Self::call(callable, args))
                }
                0x81 => {
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    self.push(Self::call(cls, args))
                }
                0x92 => {
                    let _kwargs = self.pop()?;
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    self.push(Self::call(cls, args))
                }
                b'b' => {
                    let state = self.pop()?;
                    let object = self.pop()?;
                    // Dicts and lists carry their contents already (OrderedDict's BUILD only
                    // sets attributes such as torch's `_metadata`).
                    let built = match object {
                        o @ (Value::Dict(_) | Value::List(_)) => o,
                        o => Value::Build {
                            object: Box::new(o),
                            state: Box::new(state),
                        },
                    };
                    self.push(built)
                }
                b'Q' => {
                    let pid = self.pop()?;
                    self.push(Value::PersistentId(Box::new(pid)))
                }
                b'P' => {
                    let line = self.line()?.to_owned();
                    self.push(Value::PersistentId(Box::new(Value::Str(line))))
                }
                b'0' => {
                    self.pop()?;
                }
                b'2' => {
                    let v = self.pop()?;
                    self.charge(&v)?;
                    self.push(v.clone());
                    self.push(v)
                }
                b'1' => {
                    self.pop_mark()?;
                }
                other => return self.err(format!("unknown opcode 0x{other:02x}")),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decodes_a_protocol_2_dict() {
        // pickle.dumps({'a': [1, 2.5, 'x'], 'b': (True, None)}, protocol=2)
        let bytes = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01]q\x02(K\x01G@\x04\x00\x00\x00\x00\x00\x00X\x01\x00\x00\x00xq\x03eX\x01\x00\x00\x00bq\x04\x88N\x86q\x05u.";
        let v = parse(bytes).expect("parses");
        assert_eq!(
            v,
            Value::Dict(vec![
                (
                    Value::Str("a".into()),
                    Value::List(vec![
                        Value::Int(1),
                        Value::Float(2.5),
                        Value::Str("x".into())
                    ])
                ),
                (
                    Value::Str("b".into()),
                    Value::Tuple(vec![Value::Bool(true), Value::None])
                ),
            ])
        );
    }

    #[test]
    fn truncated_stream_names_the_offset() {
        let bytes = b"\x80\x02}q\x00(X\x09\x00\x00\x00ab";
        let e = parse(bytes).expect_err("truncated");
        assert_eq!(e.offset, 6, "{e}");
    }

    #[test]
    fn a_pickle_that_doubles_itself_is_refused() {
        // EMPTY_LIST, then 60 × (DUP, APPEND): each round appends a copy of the list to
        // itself, 2^60 values in the end. Found by the `pickle` fuzz target (a timeout).
        let mut data = b"\x80\x02]".to_vec();
        for _ in 0..60 {
            data.extend(b"2a");
        }
        data.push(b'.');
        let e = parse(&data).expect_err("refused");
        assert!(e.reason.contains("copies more than"), "{e:?}");
    }
}
