//! Problems found in a graph file, with the file, line and column of each, rendered as
//! plain lines (logs, tests) or with source excerpts and carets (a terminal).

use std::fmt;
use std::ops::Range;
use std::sync::Arc;

use miette::{Diagnostic, GraphicalReportHandler, GraphicalTheme, LabeledSpan, NamedSource};
use serde::Serialize;

/// One problem in a graph.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Problem {
    /// A stable kebab-case name: `unknown-op`, `type-mismatch`, `cycle` ...
    pub code: &'static str,
    pub message: String,
    /// Byte range in the file; None where the problem came from the command line.
    #[serde(skip)]
    pub span: Option<Range<usize>>,
    /// What the caret under the span says.
    pub label: String,
    pub help: Option<String>,
    pub node: Option<String>,
    pub port: Option<String>,
}

impl Problem {
    pub fn new(code: &'static str, message: impl Into<String>, span: Option<Range<usize>>) -> Self {
        Problem {
            code,
            message: message.into(),
            span,
            label: String::new(),
            help: None,
            node: None,
            port: None,
        }
    }

    pub fn label(mut self, label: impl Into<String>) -> Self {
        self.label = label.into();
        self
    }

    pub fn help(mut self, help: Option<String>) -> Self {
        self.help = help;
        self
    }

    pub fn node(mut self, node: &str) -> Self {
        self.node = Some(node.to_owned());
        self
    }

    pub fn port(mut self, port: &str) -> Self {
        self.port = Some(port.to_owned());
        self
    }
}

/// Every problem found in one graph file.
#[derive(Debug, Clone)]
pub struct GraphReport {
    pub path: String,
    pub text: Arc<str>,
    pub problems: Vec<Problem>,
}

impl GraphReport {
    /// 1-based line and column (in characters) of a byte offset.
    pub fn line_col(&self, offset: usize) -> (usize, usize) {
        let before = &self.text[..offset.min(self.text.len())];
        let line = before.matches('\n').count() + 1;
        let line_start = before.rfind('\n').map_or(0, |i| i + 1);
        (line, before[line_start..].chars().count() + 1)
    }

    /// `file:line:col: error[code]: message` per problem, with `help:` lines.
    pub fn render_plain(&self) -> String {
        let mut out = String::new();
        for problem in &self.problems {
            let location = match &problem.span {
                Some(span) => {
                    let (line, col) = self.line_col(span.start);
                    format!("{}:{line}:{col}", self.path)
                }
                None => format!("{} (command line)", self.path),
            };
            out.push_str(&format!(
                "{location}: error[{}]: {}\n",
                problem.code, problem.message
            ));
            if let Some(help) = &problem.help {
                out.push_str(&format!("  help: {help}\n"));
            }
        }
        out
    }

    /// Source excerpts with carets, as a terminal shows them.
    pub fn render_fancy(&self, color: bool) -> String {
        let theme = if color {
            GraphicalTheme::unicode()
        } else {
            GraphicalTheme::unicode_nocolor()
        };
        let handler = GraphicalReportHandler::new_themed(theme).with_width(100);
        let source = NamedSource::new(self.path.clone(), self.text.to_string());
        let mut out = String::new();
        for problem in &self.problems {
            let diagnostic = Rendered {
                problem,
                source: &source,
            };
            // Writing into a String cannot fail.
            let _ = handler.render_report(&mut out, &diagnostic);
        }
        out.push_str(&self.summary());
        out.push('\n');
        out
    }

    pub fn summary(&self) -> String {
        let n = self.problems.len();
        format!(
            "{}: {n} problem{} found",
            self.path,
            if n == 1 { "" } else { "s" }
        )
    }
}

impl fmt::Display for GraphReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.render_plain())
    }
}

impl std::error::Error for GraphReport {}

struct Rendered<'a> {
    problem: &'a Problem,
    source: &'a NamedSource<String>,
}

impl fmt::Debug for Rendered<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.problem.message)
    }
}

impl fmt::Display for Rendered<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.problem.message)
    }
}

impl std::error::Error for Rendered<'_> {}

impl Diagnostic for Rendered<'_> {
    fn code<'b>(&'b self) -> Option<Box<dyn fmt::Display + 'b>> {
        Some(Box::new(self.problem.code))
    }

    fn help<'b>(&'b self) -> Option<Box<dyn fmt::Display + 'b>> {
        self.problem
            .help
            .as_ref()
            .map(|h| Box::new(h) as Box<dyn fmt::Display>)
    }

    fn source_code(&self) -> Option<&dyn miette::SourceCode> {
        self.problem
            .span
            .as_ref()
            .map(|_| self.source as &dyn miette::SourceCode)
    }

    fn labels(&self) -> Option<Box<dyn Iterator<Item = LabeledSpan> + '_>> {
        let span = self.problem.span.clone()?;
        let label = (!self.problem.label.is_empty()).then(|| self.problem.label.clone());
        Some(Box::new(std::iter::once(LabeledSpan::new_with_span(
            label, span,
        ))))
    }
}
