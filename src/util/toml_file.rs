//! The one error for TOML config files: a read failure keeps the I/O error as its source, a parse
//! failure names the file, line and column on one line.

use serde::de::DeserializeOwned;
use std::path::{Path, PathBuf};

/// Reading or parsing a TOML config file failed.
#[derive(Debug, thiserror::Error)]
pub enum TomlFileError {
    /// The file could not be read (its I/O error is the source).
    #[error("reading {}", .path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The text is not TOML of the expected shape. The parser's error is kept in `error`, not in
    /// the source chain: its `Display` is a multi-line snippet, `message` its one-line gist.
    #[error("{}:{line}:{column}: {message}", .path.display())]
    Parse {
        path: PathBuf,
        /// 1-based line of the offending key or value (1 when the parser gives no position).
        line: usize,
        /// 1-based column (in characters).
        column: usize,
        message: String,
        error: Box<toml::de::Error>,
    },
}

impl TomlFileError {
    /// A parse error of `text` (read from `path`), located by the parser's span.
    pub fn parse(path: &Path, text: &str, error: toml::de::Error) -> Self {
        let (line, column, message) = toml_error_parts(&error, text);
        Self::Parse {
            path: path.into(),
            line,
            column,
            message,
            error: Box::new(error),
        }
    }
}

/// Line, column (1-based) and one-line message of a TOML parse error in `text`.
pub fn toml_error_parts(e: &toml::de::Error, text: &str) -> (usize, usize, String) {
    let offset = e.span().map(|s| s.start).unwrap_or(0).min(text.len());
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map(|l| l.chars().count()).unwrap_or(0) + 1;
    let message = e.message().split_whitespace().collect::<Vec<_>>().join(" ");
    (line, column, message)
}

/// The text of a config file.
pub fn read_text(path: &Path) -> Result<String, TomlFileError> {
    std::fs::read_to_string(path).map_err(|source| TomlFileError::Read {
        path: path.into(),
        source,
    })
}

/// Parse `text`, read from `path` (which names it in errors), as a `T`.
pub fn parse_toml<T: DeserializeOwned>(text: &str, path: &Path) -> Result<T, TomlFileError> {
    toml::from_str(text).map_err(|e| TomlFileError::parse(path, text, e))
}

/// Read and parse a TOML file as a `T`.
pub fn load_toml<T: DeserializeOwned>(path: &Path) -> Result<T, TomlFileError> {
    parse_toml(&read_text(path)?, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct T {
        a: f64,
    }

    #[test]
    fn errors_are_one_line_with_their_place() {
        let e = parse_toml::<T>("a = 1.0\nb = 2\n", Path::new("x.toml")).unwrap_err();
        let msg = e.to_string();
        assert!(msg.starts_with("x.toml:2:1: unknown field `b`"), "{msg}");
        assert!(!msg.contains('\n'), "{msg}");
        let e = load_toml::<T>(Path::new("/nonexistent/usview.toml")).unwrap_err();
        assert_eq!(e.to_string(), "reading /nonexistent/usview.toml");
        assert!(std::error::Error::source(&e).is_some());
    }
}
