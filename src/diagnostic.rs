//! Errors that point into a pipeline file: file, line, column, the line itself, a caret
//! under the offending text, and a suggestion.

use std::fmt;
use std::ops::Range;
use std::path::Path;

#[derive(Debug, Clone)]
pub struct Diagnostic {
    pub message: String,
    pub file: String,
    pub line: usize,
    pub column: usize,
    pub source_line: String,
    pub width: usize,
    pub help: Option<String>,
}

impl Diagnostic {
    /// A diagnostic about `span` (byte offsets) of `text`, the content of `file`.
    pub fn at(file: &Path, text: &str, span: Range<usize>, message: impl Into<String>) -> Self {
        let start = span.start.min(text.len());
        let line_start = text[..start].rfind('\n').map_or(0, |i| i + 1);
        let line_end = text[start..].find('\n').map_or(text.len(), |i| start + i);
        let line = text[..start].matches('\n').count() + 1;
        let column = text[line_start..start].chars().count() + 1;
        let width = text[start..span.end.clamp(start, line_end)]
            .chars()
            .count()
            .max(1);
        Diagnostic {
            message: message.into(),
            file: file.display().to_string(),
            line,
            column,
            source_line: text[line_start..line_end].trim_end().to_string(),
            width,
            help: None,
        }
    }

    /// A diagnostic about a file as a whole (one that cannot be read): no line to show.
    pub fn whole_file(file: &Path, message: impl Into<String>) -> Self {
        Diagnostic {
            message: message.into(),
            file: file.display().to_string(),
            line: 0,
            column: 0,
            source_line: String::new(),
            width: 0,
            help: None,
        }
    }

    pub fn help(mut self, help: impl Into<String>) -> Self {
        self.help = Some(help.into());
        self
    }

    /// Adds "did you mean `x`?" when some candidate is close to `wrong`, else lists them.
    pub fn suggest<'a>(self, wrong: &str, candidates: impl IntoIterator<Item = &'a str>) -> Self {
        let candidates: Vec<&str> = candidates.into_iter().collect();
        match nearest(wrong, &candidates) {
            Some(best) => self.help(format!("did you mean `{best}`?")),
            None if candidates.is_empty() => self,
            None => self.help(format!(
                "expected one of: {}",
                candidates
                    .iter()
                    .map(|c| format!("`{c}`"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )),
        }
    }
}

/// The candidate closest to `wrong`, if it is close enough to be a plausible typo.
pub fn nearest<'a>(wrong: &str, candidates: &[&'a str]) -> Option<&'a str> {
    candidates
        .iter()
        .map(|c| (strsim::damerau_levenshtein(wrong, c), *c))
        .filter(|(d, c)| *d <= (c.len().max(wrong.len()) / 3).max(1))
        .min()
        .map(|(_, c)| c)
}

impl fmt::Display for Diagnostic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let gutter = self.line.to_string().len();
        writeln!(f, "error: {}", self.message)?;
        if self.line == 0 {
            // Made by `whole_file`.
            write!(f, "{:gutter$}--> {}", "", self.file)?;
            if let Some(help) = &self.help {
                write!(f, "\n{:gutter$} = help: {help}", "")?;
            }
            return Ok(());
        }
        writeln!(
            f,
            "{:gutter$}--> {}:{}:{}",
            "", self.file, self.line, self.column
        )?;
        writeln!(f, "{:gutter$} |", "")?;
        writeln!(f, "{} | {}", self.line, self.source_line)?;
        write!(
            f,
            "{:gutter$} | {}{}",
            "",
            " ".repeat(self.column - 1),
            "^".repeat(self.width)
        )?;
        if let Some(help) = &self.help {
            write!(f, "\n{:gutter$} = help: {help}", "")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_at_line_and_column() {
        let text = "[stage.a]\nveiws = 3\n";
        let d = Diagnostic::at(Path::new("p.toml"), text, 10..15, "unknown param `veiws`")
            .suggest("veiws", ["views", "kind"]);
        let shown = d.to_string();
        assert!(shown.contains("p.toml:2:1"), "{shown}");
        assert!(shown.contains("2 | veiws = 3"), "{shown}");
        assert!(shown.contains("^^^^^"), "{shown}");
        assert!(shown.contains("did you mean `views`?"), "{shown}");
    }
}
