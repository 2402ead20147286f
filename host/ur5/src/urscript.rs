//! The URScript subset the emulator runs and the client sends over the
//! primary/secondary interface (TCP 30002): `speedj(qd, a, t)`,
//! `speedl(xd, a, t)`, `movej(q, a, v, t, r)`, `movel(pose, a, v, t, r)`,
//! `stopj(a)`, `servoj(q, a, v, t, lookahead_time, gain)`; arguments
//! positional or by keyword (as the UR script manual names them), joint
//! vectors as `[..]`, poses as `p[x, y, z, rx, ry, rz]` (m, rotation vector
//! in rad), optional defaults as in the manual, `#` comments, and one
//! `def name(): ... end` wrapper around a statement list.
//!
//! Anything else is a [`ScriptError`]: unsupported functions are reported
//! like the controller's `compile_error_name_not_found`, malformed text like
//! its `syntax_error_on_line`, and the whole program is refused (a refused
//! program changes nothing).

use std::fmt::Write as _;

/// Either joints (rad) or a pose (`p[...]`: m and rotation vector).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Target {
    Joints([f64; 6]),
    Pose([f64; 6]),
}

/// One statement of the subset; units as in URScript (rad, m, s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// Joint speeds (rad/s), acceleration (rad/s^2), optional duration (s).
    Speedj {
        qd: [f64; 6],
        a: f64,
        t: Option<f64>,
    },
    /// Tool speed `[m/s x3, rad/s x3]` in the base frame, tool acceleration (m/s^2).
    Speedl {
        xd: [f64; 6],
        a: f64,
        t: Option<f64>,
    },
    /// Joint-space move (a rad/s^2, v rad/s; t > 0 sets the duration).
    Movej {
        target: Target,
        a: f64,
        v: f64,
        t: f64,
        r: f64,
    },
    /// Linear tool move (a m/s^2, v m/s).
    Movel {
        target: Target,
        a: f64,
        v: f64,
        t: f64,
        r: f64,
    },
    /// Decelerate every joint to rest at `a` rad/s^2.
    Stopj { a: f64 },
    /// Track joint position `q` for `t` seconds.
    Servoj {
        q: [f64; 6],
        a: f64,
        v: f64,
        t: f64,
        lookahead_time: f64,
        gain: f64,
    },
}

/// Why a program was refused, with where.
#[derive(Debug, Clone, PartialEq)]
pub struct ScriptError {
    /// 1-based line and column.
    pub line: u32,
    pub column: u32,
    pub kind: ScriptErrorKind,
}

#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum ScriptErrorKind {
    /// Not valid in the subset's grammar (`what` was found).
    Syntax { what: String },
    /// A function outside the supported subset.
    UnknownFunction { name: String },
    /// A call with wrong arguments (count, names, vector lengths).
    BadArguments { function: String, reason: String },
    /// The program is longer than [`MAX_PROGRAM_BYTES`].
    TooLong { bytes: usize },
}

/// Longest program accepted.
pub const MAX_PROGRAM_BYTES: usize = 64 * 1024;

impl ScriptError {
    /// The controller-style text of the runtime-exception message
    /// (`syntax_error_on_line:L:...`, `compile_error_name_not_found:NAME`).
    pub fn controller_text(&self) -> String {
        match &self.kind {
            ScriptErrorKind::UnknownFunction { name } => {
                format!("compile_error_name_not_found:{name}:")
            }
            ScriptErrorKind::BadArguments { function, reason } => format!(
                "compile_error_bad_arguments:{}:{function}: {reason}",
                self.line
            ),
            ScriptErrorKind::Syntax { what } => {
                format!("syntax_error_on_line:{}:{what}:", self.line)
            }
            ScriptErrorKind::TooLong { bytes } => {
                format!("syntax_error_on_line:1:program of {bytes} bytes is too long:")
            }
        }
    }
}

impl core::fmt::Display for ScriptError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let (l, c) = (self.line, self.column);
        match &self.kind {
            ScriptErrorKind::Syntax { what } => write!(
                f,
                "URScript syntax error at line {l}, column {c}: unexpected {what}"
            ),
            ScriptErrorKind::UnknownFunction { name } => write!(
                f,
                "URScript line {l}: `{name}` is not in the supported subset (speedj, speedl, movej, movel, stopj, servoj)"
            ),
            ScriptErrorKind::BadArguments { function, reason } => {
                write!(f, "URScript line {l}: {function}: {reason}")
            }
            ScriptErrorKind::TooLong { bytes } => write!(
                f,
                "URScript program of {bytes} bytes exceeds {MAX_PROGRAM_BYTES}: send it in parts"
            ),
        }
    }
}

impl std::error::Error for ScriptError {}

#[derive(Debug, Clone, PartialEq)]
enum Tok {
    Ident(String),
    Num(f64),
    LBracket,
    PBracket,
    RBracket,
    LParen,
    RParen,
    Comma,
    Eq,
    Colon,
    Newline,
    Minus,
}

fn describe(t: Option<&(Tok, u32, u32)>) -> String {
    match t.map(|t| &t.0) {
        None => "end of program".into(),
        Some(Tok::Ident(s)) => format!("`{s}`"),
        Some(Tok::Num(n)) => format!("number {n}"),
        Some(Tok::Newline) => "end of line".into(),
        Some(other) => format!("{other:?}"),
    }
}

fn tokenize(src: &str) -> Result<Vec<(Tok, u32, u32)>, ScriptError> {
    let mut out = Vec::new();
    for (li, line) in src.lines().enumerate() {
        let ln = li as u32 + 1;
        let b = line.as_bytes();
        let mut i = 0;
        while i < b.len() {
            let col = i as u32 + 1;
            let c = b[i];
            let simple = match c {
                b'[' => Some(Tok::LBracket),
                b']' => Some(Tok::RBracket),
                b'(' => Some(Tok::LParen),
                b')' => Some(Tok::RParen),
                b',' => Some(Tok::Comma),
                b'=' => Some(Tok::Eq),
                b':' => Some(Tok::Colon),
                b'-' => Some(Tok::Minus),
                _ => None,
            };
            if let Some(t) = simple {
                out.push((t, ln, col));
                i += 1;
            } else if c == b'#' {
                break;
            } else if c.is_ascii_whitespace() {
                i += 1;
            } else if c == b'p' && b.get(i + 1) == Some(&b'[') {
                out.push((Tok::PBracket, ln, col));
                i += 2;
            } else if c.is_ascii_alphabetic() || c == b'_' {
                let s = i;
                while i < b.len() && (b[i].is_ascii_alphanumeric() || b[i] == b'_') {
                    i += 1;
                }
                out.push((Tok::Ident(line[s..i].to_string()), ln, col));
            } else if c.is_ascii_digit() || c == b'.' || c == b'+' {
                let s = i;
                i += 1;
                while i < b.len()
                    && (b[i].is_ascii_digit()
                        || b[i] == b'.'
                        || b[i] == b'e'
                        || b[i] == b'E'
                        || ((b[i] == b'-' || b[i] == b'+') && matches!(b[i - 1], b'e' | b'E')))
                {
                    i += 1;
                }
                let text = &line[s..i];
                match text.parse::<f64>() {
                    Ok(v) if v.is_finite() => out.push((Tok::Num(v), ln, col)),
                    _ => {
                        return Err(ScriptError {
                            line: ln,
                            column: col,
                            kind: ScriptErrorKind::Syntax {
                                what: format!("`{text}`"),
                            },
                        })
                    }
                }
            } else {
                let ch = line[i..].chars().next().unwrap_or('?');
                return Err(ScriptError {
                    line: ln,
                    column: col,
                    kind: ScriptErrorKind::Syntax {
                        what: format!("character `{ch}`"),
                    },
                });
            }
        }
        out.push((Tok::Newline, ln, b.len() as u32 + 1));
    }
    Ok(out)
}

#[derive(Debug, Clone, PartialEq)]
enum Arg {
    Num(f64),
    List(Vec<f64>),
    Pose(Vec<f64>),
}

struct Parser {
    toks: Vec<(Tok, u32, u32)>,
    at: usize,
}

impl Parser {
    fn peek(&self) -> Option<&Tok> {
        self.toks.get(self.at).map(|t| &t.0)
    }
    fn err_here(&self) -> ScriptError {
        let (line, column) = self
            .toks
            .get(self.at)
            .or(self.toks.last())
            .map(|t| (t.1, t.2))
            .unwrap_or((1, 1));
        ScriptError {
            line,
            column,
            kind: ScriptErrorKind::Syntax {
                what: describe(self.toks.get(self.at)),
            },
        }
    }
    fn expect(&mut self, t: Tok) -> Result<(), ScriptError> {
        if self.peek() == Some(&t) {
            self.at += 1;
            Ok(())
        } else {
            Err(self.err_here())
        }
    }
    fn skip_newlines(&mut self) {
        while self.peek() == Some(&Tok::Newline) {
            self.at += 1;
        }
    }
    fn number(&mut self) -> Result<f64, ScriptError> {
        let neg = if self.peek() == Some(&Tok::Minus) {
            self.at += 1;
            true
        } else {
            false
        };
        match self.peek() {
            Some(Tok::Num(v)) => {
                let v = *v;
                self.at += 1;
                Ok(if neg { -v } else { v })
            }
            _ => Err(self.err_here()),
        }
    }
    fn list(&mut self) -> Result<Vec<f64>, ScriptError> {
        let mut v = Vec::new();
        if self.peek() == Some(&Tok::RBracket) {
            self.at += 1;
            return Ok(v);
        }
        loop {
            v.push(self.number()?);
            match self.peek() {
                Some(Tok::Comma) => self.at += 1,
                Some(Tok::RBracket) => {
                    self.at += 1;
                    return Ok(v);
                }
                _ => return Err(self.err_here()),
            }
        }
    }
    fn arg(&mut self) -> Result<Arg, ScriptError> {
        match self.peek() {
            Some(Tok::LBracket) => {
                self.at += 1;
                Ok(Arg::List(self.list()?))
            }
            Some(Tok::PBracket) => {
                self.at += 1;
                Ok(Arg::Pose(self.list()?))
            }
            _ => Ok(Arg::Num(self.number()?)),
        }
    }
    /// `name(args)` then end of line.
    fn call(&mut self) -> Result<Command, ScriptError> {
        let (line, column) = (self.toks[self.at].1, self.toks[self.at].2);
        let name = match self.peek() {
            Some(Tok::Ident(n)) => n.clone(),
            _ => return Err(self.err_here()),
        };
        if signature(&name).is_none() {
            return Err(ScriptError {
                line,
                column,
                kind: ScriptErrorKind::UnknownFunction { name },
            });
        }
        self.at += 1;
        self.expect(Tok::LParen)?;
        let mut positional = Vec::new();
        let mut named: Vec<(String, Arg)> = Vec::new();
        if self.peek() != Some(&Tok::RParen) {
            loop {
                let kw = match (self.peek(), self.toks.get(self.at + 1).map(|t| &t.0)) {
                    (Some(Tok::Ident(k)), Some(Tok::Eq)) => Some(k.clone()),
                    _ => None,
                };
                if let Some(k) = kw {
                    self.at += 2;
                    named.push((k, self.arg()?));
                } else if named.is_empty() {
                    positional.push(self.arg()?);
                } else {
                    // Positional after keyword: not allowed.
                    return Err(self.err_here());
                }
                match self.peek() {
                    Some(Tok::Comma) => self.at += 1,
                    Some(Tok::RParen) => break,
                    _ => return Err(self.err_here()),
                }
            }
        }
        self.expect(Tok::RParen)?;
        if self.peek() != Some(&Tok::Newline) && self.peek().is_some() {
            return Err(self.err_here());
        }
        build(&name, positional, named).map_err(|kind| ScriptError { line, column, kind })
    }
}

/// Parameter names and defaults (None: required) per function, as in the
/// UR script manual.
fn signature(name: &str) -> Option<&'static [(&'static str, Option<f64>)]> {
    Some(match name {
        "speedj" => &[("qd", None), ("a", Some(1.4)), ("t", Some(f64::NAN))],
        "speedl" => &[("xd", None), ("a", Some(1.2)), ("t", Some(f64::NAN))],
        "movej" => &[
            ("q", None),
            ("a", Some(1.4)),
            ("v", Some(1.05)),
            ("t", Some(0.0)),
            ("r", Some(0.0)),
        ],
        "movel" => &[
            ("pose", None),
            ("a", Some(1.2)),
            ("v", Some(0.25)),
            ("t", Some(0.0)),
            ("r", Some(0.0)),
        ],
        "stopj" => &[("a", None)],
        "servoj" => &[
            ("q", None),
            ("a", Some(0.0)),
            ("v", Some(0.0)),
            ("t", Some(0.008)),
            ("lookahead_time", Some(0.1)),
            ("gain", Some(300.0)),
        ],
        _ => return None,
    })
}

fn build(
    name: &str,
    positional: Vec<Arg>,
    named: Vec<(String, Arg)>,
) -> Result<Command, ScriptErrorKind> {
    let sig =
        signature(name).ok_or_else(|| ScriptErrorKind::UnknownFunction { name: name.into() })?;
    let bad = |reason: String| ScriptErrorKind::BadArguments {
        function: name.into(),
        reason,
    };
    if positional.len() > sig.len() {
        return Err(bad(format!(
            "{} arguments, at most {}",
            positional.len(),
            sig.len()
        )));
    }
    let mut slots: Vec<Option<Arg>> = vec![None; sig.len()];
    for (i, a) in positional.into_iter().enumerate() {
        slots[i] = Some(a);
    }
    for (k, a) in named {
        let i = sig
            .iter()
            .position(|(n, _)| *n == k)
            .ok_or_else(|| bad(format!("no parameter `{k}`")))?;
        if slots[i].is_some() {
            return Err(bad(format!("`{k}` given twice")));
        }
        slots[i] = Some(a);
    }
    let num = |i: usize| -> Result<f64, ScriptErrorKind> {
        match &slots[i] {
            Some(Arg::Num(v)) => Ok(*v),
            Some(_) => Err(bad(format!("`{}` must be a number", sig[i].0))),
            None => sig[i]
                .1
                .ok_or_else(|| bad(format!("`{}` is required", sig[i].0))),
        }
    };
    let opt = |i: usize| num(i).map(|v| if v.is_nan() { None } else { Some(v) });
    let vec6 = |i: usize, pose_ok: bool, joints_ok: bool| -> Result<Target, ScriptErrorKind> {
        let six = |v: &Vec<f64>| -> Result<[f64; 6], ScriptErrorKind> {
            <[f64; 6]>::try_from(v.as_slice())
                .map_err(|_| bad(format!("`{}` needs 6 numbers, got {}", sig[i].0, v.len())))
        };
        match &slots[i] {
            Some(Arg::List(v)) if joints_ok => Ok(Target::Joints(six(v)?)),
            Some(Arg::Pose(v)) if pose_ok => Ok(Target::Pose(six(v)?)),
            Some(_) => Err(bad(format!(
                "`{}` must be a {}",
                sig[i].0,
                match (pose_ok, joints_ok) {
                    (true, true) => "joint list [..] or pose p[..]",
                    (true, false) => "pose p[..]",
                    _ => "list [..]",
                }
            ))),
            None => Err(bad(format!("`{}` is required", sig[i].0))),
        }
    };
    let joints = |i: usize| -> Result<[f64; 6], ScriptErrorKind> {
        match vec6(i, false, true)? {
            Target::Joints(v) | Target::Pose(v) => Ok(v),
        }
    };
    let nonneg = |what: &str, v: f64| -> Result<f64, ScriptErrorKind> {
        if v < 0.0 {
            Err(bad(format!("`{what}` = {v} must not be negative")))
        } else {
            Ok(v)
        }
    };
    Ok(match name {
        "speedj" => Command::Speedj {
            qd: joints(0)?,
            a: nonneg("a", num(1)?)?,
            t: opt(2)?,
        },
        "speedl" => Command::Speedl {
            xd: joints(0)?,
            a: nonneg("a", num(1)?)?,
            t: opt(2)?,
        },
        "movej" => Command::Movej {
            target: vec6(0, true, true)?,
            a: nonneg("a", num(1)?)?,
            v: nonneg("v", num(2)?)?,
            t: nonneg("t", num(3)?)?,
            r: nonneg("r", num(4)?)?,
        },
        "movel" => Command::Movel {
            target: vec6(0, true, true)?,
            a: nonneg("a", num(1)?)?,
            v: nonneg("v", num(2)?)?,
            t: nonneg("t", num(3)?)?,
            r: nonneg("r", num(4)?)?,
        },
        "stopj" => Command::Stopj {
            a: nonneg("a", num(0)?)?,
        },
        _ => Command::Servoj {
            q: joints(0)?,
            a: num(1)?,
            v: num(2)?,
            t: nonneg("t", num(3)?)?,
            lookahead_time: num(4)?,
            gain: num(5)?,
        },
    })
}

/// Parses a program: statements of the subset, optionally wrapped in one
/// `def name(): ... end`.
pub fn parse(src: &str) -> Result<Vec<Command>, ScriptError> {
    if src.len() > MAX_PROGRAM_BYTES {
        return Err(ScriptError {
            line: 1,
            column: 1,
            kind: ScriptErrorKind::TooLong { bytes: src.len() },
        });
    }
    let mut p = Parser {
        toks: tokenize(src)?,
        at: 0,
    };
    p.skip_newlines();
    let wrapped = matches!(p.peek(), Some(Tok::Ident(k)) if k == "def");
    if wrapped {
        p.at += 1;
        match p.peek() {
            Some(Tok::Ident(_)) => p.at += 1,
            _ => return Err(p.err_here()),
        }
        p.expect(Tok::LParen)?;
        p.expect(Tok::RParen)?;
        p.expect(Tok::Colon)?;
    }
    let mut out = Vec::new();
    loop {
        p.skip_newlines();
        match p.peek() {
            None if !wrapped => return Ok(out),
            None => return Err(p.err_here()),
            Some(Tok::Ident(k)) if k == "end" && wrapped => {
                p.at += 1;
                p.skip_newlines();
                return if p.peek().is_none() {
                    Ok(out)
                } else {
                    Err(p.err_here())
                };
            }
            _ => out.push(p.call()?),
        }
    }
}

fn list(out: &mut String, v: &[f64; 6]) {
    out.push('[');
    for (i, x) in v.iter().enumerate() {
        if i > 0 {
            out.push_str(", ");
        }
        // `{:?}` prints the shortest text that parses back to the same f64.
        let _ = write!(out, "{x:?}");
    }
    out.push(']');
}

fn target(out: &mut String, t: &Target) {
    match t {
        Target::Joints(v) => list(out, v),
        Target::Pose(v) => {
            out.push('p');
            list(out, v)
        }
    }
}

impl Command {
    /// One line of URScript (no newline) that [`parse`] reads back equal.
    pub fn to_urscript(&self) -> String {
        let mut s = String::new();
        match self {
            Command::Speedj { qd, a, t } | Command::Speedl { xd: qd, a, t } => {
                s.push_str(if matches!(self, Command::Speedj { .. }) {
                    "speedj("
                } else {
                    "speedl("
                });
                list(&mut s, qd);
                let _ = write!(s, ", a={a:?}");
                if let Some(t) = t {
                    let _ = write!(s, ", t={t:?}");
                }
            }
            Command::Movej {
                target: tg,
                a,
                v,
                t,
                r,
            }
            | Command::Movel {
                target: tg,
                a,
                v,
                t,
                r,
            } => {
                s.push_str(if matches!(self, Command::Movej { .. }) {
                    "movej("
                } else {
                    "movel("
                });
                target(&mut s, tg);
                let _ = write!(s, ", a={a:?}, v={v:?}, t={t:?}, r={r:?}");
            }
            Command::Stopj { a } => {
                let _ = write!(s, "stopj({a:?}");
            }
            Command::Servoj {
                q,
                a,
                v,
                t,
                lookahead_time,
                gain,
            } => {
                s.push_str("servoj(");
                list(&mut s, q);
                let _ = write!(
                    s,
                    ", a={a:?}, v={v:?}, t={t:?}, lookahead_time={lookahead_time:?}, gain={gain:?}"
                );
            }
        }
        s.push(')');
        s
    }
}

#[cfg(test)]
#[allow(clippy::approx_constant)]
mod tests {
    use super::*;

    #[test]
    fn manual_forms_parse() {
        let p = parse("movej([0,1.57,-1.57,3.14,-1.57,1.57],a=1.4, v=1.05, t=0, r=0)").unwrap();
        assert_eq!(
            p,
            [Command::Movej {
                target: Target::Joints([0.0, 1.57, -1.57, 3.14, -1.57, 1.57]),
                a: 1.4,
                v: 1.05,
                t: 0.0,
                r: 0.0
            }]
        );
        let p = parse("def prog():\n  # comment\n  movel(p[0.2,0.3,0.5,0,0,3.14], a=1.2, v=0.25)\n  stopj(2)\nend\n").unwrap();
        assert_eq!(p.len(), 2);
        assert!(matches!(p[0], Command::Movel { target: Target::Pose(_), v, .. } if v == 0.25));
        assert_eq!(
            parse("speedj([0.2,0.3,0.1,0.05,0,0], 0.5, 0.5)").unwrap()[0],
            Command::Speedj {
                qd: [0.2, 0.3, 0.1, 0.05, 0.0, 0.0],
                a: 0.5,
                t: Some(0.5)
            }
        );
        assert_eq!(
            parse("speedl([0.5,0.4,0,0,0,0], 0.5)").unwrap()[0],
            Command::Speedl {
                xd: [0.5, 0.4, 0.0, 0.0, 0.0, 0.0],
                a: 0.5,
                t: None
            }
        );
        let s = parse("servoj([0,0,0,0,0,0], 0, 0, 0.002, 0.1, 300)").unwrap();
        assert!(matches!(s[0], Command::Servoj { t, gain, .. } if t == 0.002 && gain == 300.0));
        assert_eq!(parse("stopj(a=-1e0)").unwrap_err().line, 1);
        assert_eq!(
            parse("movej([1,2,3,4,5,6], v=-.5e-1)").unwrap_err().kind,
            ScriptErrorKind::BadArguments {
                function: "movej".into(),
                reason: "`v` = -0.05 must not be negative".into()
            }
        );
    }

    #[test]
    fn everything_else_is_an_error() {
        let e = parse("set_digital_out(1, True)").unwrap_err();
        assert!(
            matches!(e.kind, ScriptErrorKind::UnknownFunction { ref name } if name == "set_digital_out")
        );
        assert!(e
            .controller_text()
            .starts_with("compile_error_name_not_found:"));
        for bad in [
            "movej([1,2,3], a=1)",
            "movej(p[1,2,3,4,5,6] a=1)",
            "movej(a=1, [1,2,3,4,5,6])",
            "stopj()",
            "stopj(1) stopj(2)",
            "def f():\n stopj(1)\n",
            "movej([1,2,3,4,5,6], x=3)",
            "speedj([0,0,0,0,0,0], 1, 2, 3)",
            "stopj(1e999)",
            "stopj(1; 2)",
            "x = 3",
        ] {
            let e = parse(bad).unwrap_err();
            assert!(e.line >= 1, "{bad}: {e}");
        }
        let e = parse("stopj(1)\nmovej([1,2,3])").unwrap_err();
        assert_eq!(e.line, 2);
        assert!(parse("").unwrap().is_empty());
    }

    proptest::proptest! {
        #[test]
        fn random_text_never_panics(s in "[ -~\n]{0,80}") {
            let _ = parse(&s);
        }

        #[test]
        fn commands_round_trip(q in proptest::array::uniform6(-10.0f64..10.0), a in 0.0f64..5.0, t in 0.0f64..3.0) {
            for c in [
                Command::Speedj { qd: q, a, t: Some(t) },
                Command::Speedl { xd: q, a, t: None },
                Command::Movej { target: Target::Joints(q), a, v: 1.0, t, r: 0.0 },
                Command::Movel { target: Target::Pose(q), a, v: 0.25, t: 0.0, r: 0.0 },
                Command::Stopj { a },
                Command::Servoj { q, a: 0.0, v: 0.0, t, lookahead_time: 0.1, gain: 300.0 },
            ] {
                proptest::prop_assert_eq!(parse(&c.to_urscript()).unwrap(), vec![c]);
            }
        }
    }
}
