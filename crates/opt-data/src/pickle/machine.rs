//! The pickle virtual machine: the opcodes of protocols 0–5 on a stack and a memo, bounded in
//! nesting and in the copies `DUP` and memo `GET`s make.

use std::collections::HashMap;

use super::numpy::{Constructor, build, reduce, resolve_global};
use super::{ArrayData, NdArray, PickleError, PickleValue};

/// Internal stack items: values plus the intermediate objects of numpy's reconstruction.
#[derive(Debug, Clone)]
pub(super) enum Item {
    Value(PickleValue),
    Mark,
    Global(Constructor),
    /// `_reconstruct(ndarray, (0,), b'b')`, waiting for its `BUILD` state.
    PendingArray,
}

struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        if n > self.data.len() - self.pos {
            return Err(PickleError::Truncated(self.data.len()));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }
    fn le<const N: usize>(&mut self) -> Result<[u8; N], PickleError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }
    fn line_bytes(&mut self) -> Result<&'a [u8], PickleError> {
        let start = self.pos;
        while self.pos < self.data.len() && self.data[self.pos] != b'\n' {
            self.pos += 1;
        }
        if self.pos >= self.data.len() {
            return Err(PickleError::Truncated(self.data.len()));
        }
        let s = &self.data[start..self.pos];
        self.pos += 1;
        Ok(s)
    }

    fn line(&mut self) -> Result<&'a str, PickleError> {
        std::str::from_utf8(self.line_bytes()?)
            .map_err(|_| PickleError::Format("non-UTF-8 text line".into()))
    }
}

fn utf8(bytes: &[u8]) -> Result<String, PickleError> {
    String::from_utf8(bytes.to_vec())
        .map_err(|_| PickleError::Format("invalid UTF-8 in a str".into()))
}

/// Protocol 0's `raw-unicode-escape` text: `\uXXXX`/`\UXXXXXXXX` escapes, other bytes latin-1.
fn raw_unicode_escape(bytes: &[u8]) -> Result<String, PickleError> {
    let mut out = String::new();
    let mut i = 0;
    while i < bytes.len() {
        let escape =
            bytes[i] == b'\\' && i + 1 < bytes.len() && matches!(bytes[i + 1], b'u' | b'U');
        if escape {
            let n = if bytes[i + 1] == b'u' { 4 } else { 8 };
            let hex = bytes
                .get(i + 2..i + 2 + n)
                .and_then(|h| std::str::from_utf8(h).ok())
                .and_then(|h| u32::from_str_radix(h, 16).ok())
                .and_then(char::from_u32)
                .ok_or_else(|| PickleError::Format("bad \\u escape in UNICODE".into()))?;
            out.push(hex);
            i += 2 + n;
        } else {
            out.push(bytes[i] as char);
            i += 1;
        }
    }
    Ok(out)
}

/// Protocol 0's `STRING` argument: a Python 2 `repr` of a byte string, decoded as latin-1.
fn python_string_literal(bytes: &[u8]) -> Result<String, PickleError> {
    let bad = || PickleError::Format("bad STRING literal".into());
    let (first, last) = (
        bytes.first().ok_or_else(bad)?,
        bytes.last().ok_or_else(bad)?,
    );
    if bytes.len() < 2 || first != last || !matches!(first, b'\'' | b'"') {
        return Err(bad());
    }
    let body = &bytes[1..bytes.len() - 1];
    let mut out = String::new();
    let mut i = 0;
    while i < body.len() {
        if body[i] != b'\\' {
            out.push(body[i] as char);
            i += 1;
            continue;
        }
        let c = *body.get(i + 1).ok_or_else(bad)?;
        i += 2;
        match c {
            b'n' => out.push('\n'),
            b't' => out.push('\t'),
            b'r' => out.push('\r'),
            b'0'..=b'7' => {
                let mut v = (c - b'0') as u32;
                for _ in 0..2 {
                    match body.get(i) {
                        Some(d @ b'0'..=b'7') => {
                            v = v * 8 + (d - b'0') as u32;
                            i += 1;
                        }
                        _ => break,
                    }
                }
                out.push(char::from_u32(v).ok_or_else(bad)?);
            }
            b'x' => {
                let h = body
                    .get(i..i + 2)
                    .and_then(|h| std::str::from_utf8(h).ok())
                    .ok_or_else(bad)?;
                out.push(u8::from_str_radix(h, 16).map_err(|_| bad())? as char);
                i += 2;
            }
            other => out.push(other as char),
        }
    }
    Ok(out)
}

fn latin1(bytes: &[u8]) -> String {
    bytes.iter().map(|b| *b as char).collect()
}

/// Two's-complement little-endian integer of any length (LONG1/LONG4).
pub(super) fn long_from_le(bytes: &[u8]) -> Result<i128, PickleError> {
    if bytes.is_empty() {
        return Ok(0);
    }
    if bytes.len() > 16 {
        let sign_ext = if bytes[bytes.len() - 1] & 0x80 != 0 {
            0xff
        } else {
            0
        };
        if bytes[16..].iter().any(|b| *b != sign_ext) {
            return Err(PickleError::Format(format!(
                "integer of {} bytes exceeds 128 bits",
                bytes.len()
            )));
        }
    }
    let n = bytes.len().min(16);
    let negative = bytes[bytes.len() - 1] & 0x80 != 0;
    let mut buf = if negative { [0xffu8; 16] } else { [0u8; 16] };
    buf[..n].copy_from_slice(&bytes[..n]);
    Ok(i128::from_le_bytes(buf))
}

/// Deepest nesting of containers a pickle may have (the datasets' pickles have 3–4 levels):
/// deeper values would overflow the stack when they are copied, compared or dropped.
pub const MAX_NESTING: usize = 100;

/// How many times its own size a pickle may expand through `DUP` and memo `GET`s, which copy
/// here (Python shares them): a small pickle doubling a list with `DUP`/`APPEND` would
/// otherwise exhaust memory.
const MAX_EXPANSION: usize = 16;

/// Size units (values, and 8 bytes of strings or array data) of `v`, counted up to `cap`.
fn weight(v: &PickleValue, cap: usize) -> usize {
    let mut total = 0usize;
    let mut todo = vec![v];
    while let Some(v) = todo.pop() {
        total += 1;
        match v {
            PickleValue::Str(s) => total += s.len() / 8,
            PickleValue::Bytes(b) => total += b.len() / 8,
            PickleValue::List(items) | PickleValue::Tuple(items) | PickleValue::Set(items) => {
                todo.extend(items)
            }
            PickleValue::Dict(pairs) => todo.extend(pairs.iter().flat_map(|(k, v)| [k, v])),
            PickleValue::Array(a) => match &a.data {
                ArrayData::Object(items) => todo.extend(items),
                data => total += data.len() * a.dtype.itemsize / 8,
            },
            _ => {}
        }
        if total > cap {
            break;
        }
    }
    total
}

/// Nesting depth of `v` (a scalar is 1), counted up to `cap + 1`.
fn nesting(v: &PickleValue, cap: usize) -> usize {
    let mut deepest = 0;
    let mut todo = vec![(v, 1usize)];
    while let Some((v, d)) = todo.pop() {
        deepest = deepest.max(d);
        if deepest > cap {
            break;
        }
        match v {
            PickleValue::List(items) | PickleValue::Tuple(items) | PickleValue::Set(items) => {
                todo.extend(items.iter().map(|c| (c, d + 1)))
            }
            PickleValue::Dict(pairs) => {
                todo.extend(pairs.iter().flat_map(|(k, v)| [(k, d + 1), (v, d + 1)]))
            }
            PickleValue::Array(NdArray {
                data: ArrayData::Object(items),
                ..
            }) => todo.extend(items.iter().map(|c| (c, d + 1))),
            _ => {}
        }
    }
    deepest
}

/// Refuses a value about to go into a container when the container would nest deeper than
/// [`MAX_NESTING`].
fn check_nesting(v: &PickleValue) -> Result<(), PickleError> {
    if nesting(v, MAX_NESTING) >= MAX_NESTING {
        return Err(PickleError::Format(format!(
            "containers nested deeper than {MAX_NESTING} levels"
        )));
    }
    Ok(())
}

/// Decodes a pickle held in memory.
///
/// Bounded: containers nest at most [`MAX_NESTING`] levels, and copies made by `DUP` and
/// memo `GET`s total at most 16× the pickle's size (at least 1 Mi values).
pub fn parse_pickle(data: &[u8]) -> Result<PickleValue, PickleError> {
    let budget = data.len().saturating_mul(MAX_EXPANSION).max(1 << 20);
    let mut machine = Machine {
        r: Reader { data, pos: 0 },
        stack: Vec::new(),
        memo: HashMap::new(),
        copied: 0,
        budget,
    };
    machine.run()
}

/// The machine's state: the opcode stream, the stack, the memo and the copies made so far.
struct Machine<'a> {
    r: Reader<'a>,
    stack: Vec<Item>,
    memo: HashMap<u32, Item>,
    copied: usize,
    budget: usize,
}

fn format_error(message: impl Into<String>) -> PickleError {
    PickleError::Format(message.into())
}

impl Machine<'_> {
    /// Runs to `STOP` and returns the value left on the stack.
    fn run(&mut self) -> Result<PickleValue, PickleError> {
        loop {
            let offset = self.r.pos;
            let op = self.r.u8()?;
            match op {
                0x80 => {
                    let proto = self.r.u8()?;
                    if proto > 5 {
                        return Err(format_error(format!(
                            "pickle protocol {proto} is newer than 5"
                        )));
                    }
                }
                0x95 => {
                    self.r.le::<8>()?; // FRAME: length, framing is transparent here
                }
                b'.' => break,
                b'(' => self.stack.push(Item::Mark),
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let top = self
                        .stack
                        .last()
                        .ok_or_else(|| format_error("DUP on empty stack"))?
                        .clone();
                    self.charge(&top)?;
                    self.stack.push(top);
                }
                _ => {
                    if let Some(v) = self.literal(op)? {
                        self.stack.push(Item::Value(v));
                    } else if !(self.container(op)? || self.memo_op(op)? || self.object(op)?) {
                        return Err(PickleError::UnsupportedOpcode { opcode: op, offset });
                    }
                }
            }
        }
        match self.stack.pop() {
            Some(Item::Value(v)) => Ok(v),
            Some(other) => Err(format_error(format!(
                "pickle ends with an unfinished {other:?}"
            ))),
            None => Err(format_error("empty pickle")),
        }
    }

    /// Counts a copy of `item` against the expansion budget.
    fn charge(&mut self, item: &Item) -> Result<(), PickleError> {
        if let Item::Value(v) = item {
            self.copied = self.copied.saturating_add(weight(v, self.budget));
            if self.copied > self.budget {
                return Err(format_error(format!(
                    "repeated DUP/GET references expand the pickle past {} values \
                     ({MAX_EXPANSION}× its size)",
                    self.budget
                )));
            }
        }
        Ok(())
    }

    fn pop(&mut self) -> Result<Item, PickleError> {
        self.stack
            .pop()
            .ok_or_else(|| format_error("stack underflow"))
    }

    fn pop_value(&mut self) -> Result<PickleValue, PickleError> {
        match self.stack.pop() {
            Some(Item::Value(v)) => Ok(v),
            Some(Item::Global(c)) => Ok(PickleValue::Constructor(c)),
            Some(other) => Err(format_error(format!("expected a value, found {other:?}"))),
            None => Err(format_error("stack underflow")),
        }
    }

    /// The values down to the last `MARK`, in order; each checked for nesting (they go into a
    /// container).
    fn pop_mark(&mut self) -> Result<Vec<PickleValue>, PickleError> {
        let mut items = Vec::new();
        loop {
            match self.stack.pop() {
                Some(Item::Mark) => break,
                Some(Item::Value(v)) => items.push(v),
                Some(Item::Global(c)) => items.push(PickleValue::Constructor(c)),
                Some(other) => {
                    return Err(format_error(format!(
                        "unexpected {other:?} in a marked group"
                    )));
                }
                None => return Err(format_error("missing MARK")),
            }
        }
        items.reverse();
        Ok(items)
    }

    /// The value a literal opcode reads from the stream (constants, numbers, strings, bytes,
    /// empty containers); `None` for every other opcode.
    fn literal(&mut self, op: u8) -> Result<Option<PickleValue>, PickleError> {
        let r = &mut self.r;
        Ok(Some(match op {
            b'N' => PickleValue::None,
            0x88 => PickleValue::Bool(true),
            0x89 => PickleValue::Bool(false),
            b'I' => match r.line()? {
                "00" => PickleValue::Bool(false),
                "01" => PickleValue::Bool(true),
                s => PickleValue::Int(
                    s.parse()
                        .map_err(|_| format_error(format!("bad INT '{s}'")))?,
                ),
            },
            b'J' => PickleValue::Int(i32::from_le_bytes(r.le()?) as i128),
            b'K' => PickleValue::Int(r.u8()? as i128),
            b'M' => PickleValue::Int(u16::from_le_bytes(r.le()?) as i128),
            b'L' => {
                let s = r.line()?.trim_end_matches('L');
                PickleValue::Int(
                    s.parse()
                        .map_err(|_| format_error(format!("bad LONG '{s}'")))?,
                )
            }
            0x8a => {
                let n = r.u8()? as usize;
                PickleValue::Int(long_from_le(r.take(n)?)?)
            }
            0x8b => {
                let n = i32::from_le_bytes(r.le()?);
                if n < 0 {
                    return Err(format_error("negative LONG4 length"));
                }
                PickleValue::Int(long_from_le(r.take(n as usize)?)?)
            }
            b'F' => {
                let s = r.line()?;
                PickleValue::Float(
                    s.parse()
                        .map_err(|_| format_error(format!("bad FLOAT '{s}'")))?,
                )
            }
            b'G' => PickleValue::Float(f64::from_be_bytes(r.le()?)),
            b'S' => PickleValue::Str(python_string_literal(r.line_bytes()?)?),
            b'T' => {
                let n = u32::from_le_bytes(r.le()?) as usize;
                PickleValue::Str(latin1(r.take(n)?))
            }
            b'U' => {
                let n = r.u8()? as usize;
                PickleValue::Str(latin1(r.take(n)?))
            }
            b'V' => PickleValue::Str(raw_unicode_escape(r.line_bytes()?)?),
            0x8c => {
                let n = r.u8()? as usize;
                PickleValue::Str(utf8(r.take(n)?)?)
            }
            b'X' => {
                let n = u32::from_le_bytes(r.le()?) as usize;
                PickleValue::Str(utf8(r.take(n)?)?)
            }
            0x8d => {
                let n = u64::from_le_bytes(r.le()?) as usize;
                PickleValue::Str(utf8(r.take(n)?)?)
            }
            b'B' => {
                let n = u32::from_le_bytes(r.le()?) as usize;
                PickleValue::Bytes(r.take(n)?.to_vec())
            }
            b'C' => {
                let n = r.u8()? as usize;
                PickleValue::Bytes(r.take(n)?.to_vec())
            }
            0x8e | 0x96 => {
                let n = u64::from_le_bytes(r.le()?) as usize;
                PickleValue::Bytes(r.take(n)?.to_vec())
            }
            b']' => PickleValue::List(Vec::new()),
            b')' => PickleValue::Tuple(Vec::new()),
            b'}' => PickleValue::Dict(Vec::new()),
            0x8f => PickleValue::Set(Vec::new()),
            _ => return Ok(None),
        }))
    }

    /// Builds or extends a list, tuple, set or dict; `false` for every other opcode.
    fn container(&mut self, op: u8) -> Result<bool, PickleError> {
        match op {
            b'l' | b't' | 0x91 | b'd' => {
                let items = self.pop_mark()?;
                items.iter().try_for_each(check_nesting)?;
                let value = match op {
                    b'l' => PickleValue::List(items),
                    b't' => PickleValue::Tuple(items),
                    0x91 => PickleValue::Set(items),
                    _ => PickleValue::Dict(pairs(items, "odd number of dict items")?),
                };
                self.stack.push(Item::Value(value));
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                let mut items = Vec::with_capacity(n);
                for _ in 0..n {
                    items.push(self.pop_value()?);
                }
                items.reverse();
                items.iter().try_for_each(check_nesting)?;
                self.stack.push(Item::Value(PickleValue::Tuple(items)));
            }
            b'a' => {
                let v = self.pop_value()?;
                check_nesting(&v)?;
                match self.stack.last_mut() {
                    Some(Item::Value(PickleValue::List(l))) => l.push(v),
                    _ => return Err(format_error("APPEND to a non-list")),
                }
            }
            b'e' | 0x90 => {
                let items = self.pop_mark()?;
                items.iter().try_for_each(check_nesting)?;
                match (op, self.stack.last_mut()) {
                    (b'e', Some(Item::Value(PickleValue::List(l)))) => l.extend(items),
                    (b'e', _) => return Err(format_error("APPENDS to a non-list")),
                    (_, Some(Item::Value(PickleValue::Set(s)))) => s.extend(items),
                    _ => return Err(format_error("ADDITEMS to a non-set")),
                }
            }
            b's' => {
                let v = self.pop_value()?;
                let k = self.pop_value()?;
                check_nesting(&k)?;
                check_nesting(&v)?;
                match self.stack.last_mut() {
                    Some(Item::Value(PickleValue::Dict(d))) => d.push((k, v)),
                    _ => return Err(format_error("SETITEM on a non-dict")),
                }
            }
            b'u' => {
                let items = self.pop_mark()?;
                items.iter().try_for_each(check_nesting)?;
                let new = pairs(items, "odd number of SETITEMS values")?;
                match self.stack.last_mut() {
                    Some(Item::Value(PickleValue::Dict(d))) => d.extend(new),
                    _ => return Err(format_error("SETITEMS on a non-dict")),
                }
            }
            _ => return Ok(false),
        }
        Ok(true)
    }

    /// The memo: `PUT`s and `GET`s of every protocol; `false` for every other opcode.
    fn memo_op(&mut self, op: u8) -> Result<bool, PickleError> {
        let (key, name) = match op {
            b'p' => (
                self.r
                    .line()?
                    .parse()
                    .map_err(|_| format_error("bad PUT index"))?,
                "PUT",
            ),
            b'q' => (self.r.u8()? as u32, "BINPUT"),
            b'r' => (u32::from_le_bytes(self.r.le()?), "LONG_BINPUT"),
            0x94 => (self.memo.len() as u32, "MEMOIZE"),
            b'g' | b'h' | b'j' => {
                let key: u32 = match op {
                    b'g' => self
                        .r
                        .line()?
                        .parse()
                        .map_err(|_| format_error("bad GET index"))?,
                    b'h' => self.r.u8()? as u32,
                    _ => u32::from_le_bytes(self.r.le()?),
                };
                let item = self
                    .memo
                    .get(&key)
                    .ok_or_else(|| format_error(format!("memo key {key} missing")))?
                    .clone();
                self.charge(&item)?;
                self.stack.push(item);
                return Ok(true);
            }
            _ => return Ok(false),
        };
        let top = self
            .stack
            .last()
            .ok_or_else(|| format_error(format!("{name} on empty stack")))?
            .clone();
        self.charge(&top)?;
        self.memo.insert(key, top);
        Ok(true)
    }

    /// Globals, `REDUCE`, `BUILD` (numpy's reconstruction) and the refused `NEWOBJ`; `false` for
    /// every other opcode.
    fn object(&mut self, op: u8) -> Result<bool, PickleError> {
        match op {
            b'c' => {
                let module = self.r.line()?.to_string();
                let name = self.r.line()?.to_string();
                self.stack
                    .push(Item::Global(resolve_global(&module, &name)?));
            }
            0x93 => {
                let name = self.pop_value()?;
                let module = self.pop_value()?;
                match (module, name) {
                    (PickleValue::Str(m), PickleValue::Str(n)) => {
                        self.stack.push(Item::Global(resolve_global(&m, &n)?))
                    }
                    _ => return Err(format_error("STACK_GLOBAL needs two strings")),
                }
            }
            b'R' => {
                let args = self.pop_value()?;
                check_nesting(&args)?;
                let callable = match self.pop()? {
                    Item::Global(c) | Item::Value(PickleValue::Constructor(c)) => c,
                    other => return Err(format_error(format!("REDUCE on {other:?}"))),
                };
                let args = match args {
                    PickleValue::Tuple(a) => a,
                    other => return Err(format_error(format!("REDUCE arguments {other:?}"))),
                };
                self.stack.push(reduce(callable, args)?);
            }
            0x81 => {
                let _args = self.pop_value()?;
                let cls = self.pop()?;
                return Err(format_error(format!("NEWOBJ of {cls:?} is not supported")));
            }
            b'b' => {
                let state = self.pop_value()?;
                check_nesting(&state)?;
                let target = self.pop()?;
                self.stack.push(build(target, state)?);
            }
            _ => return Ok(false),
        }
        Ok(true)
    }
}

/// Alternating keys and values as pairs; `odd` is the error of an odd count.
fn pairs(
    items: Vec<PickleValue>,
    odd: &str,
) -> Result<Vec<(PickleValue, PickleValue)>, PickleError> {
    if !items.len().is_multiple_of(2) {
        return Err(format_error(odd));
    }
    let mut pairs = Vec::with_capacity(items.len() / 2);
    let mut it = items.into_iter();
    while let (Some(k), Some(v)) = (it.next(), it.next()) {
        pairs.push((k, v));
    }
    Ok(pairs)
}
