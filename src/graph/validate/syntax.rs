//! The file's shape: syntax errors, the top-level sections, the `[graph]` settings and
//! the `--set` overrides applied before anything is read.

use super::*;

impl Validator {
    /// The parser's problems; keys repeated inside a repeated node table are part of that
    /// one problem.
    pub(super) fn syntax_problems(
        &mut self,
        text: &str,
        errors: Vec<(String, Option<Range<usize>>)>,
    ) {
        let mut duplicate_table: Option<Range<usize>> = None;
        for (message, span) in errors {
            if let (Some(table), Some(s)) = (&duplicate_table, &span)
                && table.contains(&s.start)
            {
                continue;
            }
            if self.syntax(text, message, span) {
                duplicate_table = self.problems.last().and_then(|p| p.span.clone()).map(|s| {
                    let end = text[s.end..].find("\n[").map_or(text.len(), |i| s.end + i);
                    s.start..end
                });
            }
        }
    }

    /// Returns whether the problem was a duplicate node.
    pub(super) fn syntax(
        &mut self,
        text: &str,
        message: String,
        span: Option<Range<usize>>,
    ) -> bool {
        let first_line = message.lines().next().unwrap_or("").to_owned();
        // A repeated [nodes.NAME] table is a duplicate node: say so in those words.
        if first_line.contains("duplicate key")
            && let Some(span) = &span
        {
            let line_start = text[..span.start].rfind('\n').map_or(0, |i| i + 1);
            let line = text[line_start..].lines().next().unwrap_or("");
            if line.trim_start().starts_with("[nodes.") {
                let name = text.get(span.clone()).unwrap_or("").trim_matches('"');
                self.push(
                    Problem::new(
                        "duplicate-node",
                        format!("node `{name}` is declared twice"),
                        Some(span.clone()),
                    )
                    .label("second declaration")
                    .node(name)
                    .help(Some("node names must be unique; rename one of them".into())),
                );
                return true;
            }
        }
        self.push(
            Problem::new("toml-syntax", format!("invalid TOML: {first_line}"), span)
                .label(first_line),
        );
        false
    }

    pub(super) fn table<'a>(
        &mut self,
        value: &'a Node,
        what: &str,
    ) -> Option<&'a IndexMap<Key, Node>> {
        match value.get_ref() {
            Value::Table(t) => Some(t),
            other => {
                self.push(
                    Problem::new(
                        "not-a-table",
                        format!("{what} must be a table, found {}", other.type_name()),
                        span_of(value),
                    )
                    .label("expected a table"),
                );
                None
            }
        }
    }

    /// The `[graph]` settings and the `[nodes]` table; anything else is a problem.
    pub(super) fn sections(&mut self, root: IndexMap<Key, Node>) -> (Settings, Option<Node>) {
        let mut settings = Settings {
            name: None,
            mode: Mode::Offline,
            capacity: None,
            seed: 0,
            workers: None,
            interrupt_ends: false,
            inputs: Vec::new(),
            output: None,
            table_span: None,
            processes: Vec::new(),
        };
        let mut nodes_table = None;
        for (key, value) in root {
            match key.get_ref().as_str() {
                "graph" => {
                    settings.table_span = span_of(&key);
                    self.settings(&value, &mut settings);
                }
                "nodes" => nodes_table = Some(value),
                "processes" => settings.processes = self.declared_processes(&value),
                other => {
                    let help = did_you_mean(other, ["graph", "nodes", "processes"]);
                    self.push(
                        Problem::new(
                            "unknown-section",
                            format!("unknown section `{other}`"),
                            span_of(&key),
                        )
                        .label("expected `graph`, `nodes` or `processes`")
                        .help(help),
                    );
                }
            }
        }
        (settings, nodes_table)
    }

    pub(super) fn settings(&mut self, value: &Node, settings: &mut Settings) {
        let Some(table) = self.table(value, "`graph`") else {
            return;
        };
        for (key, value) in table {
            let found = value.get_ref();
            let bad_type = |expected: &str| {
                Problem::new(
                    "setting-type",
                    format!(
                        "graph setting `{}`: expected {expected}, found {}",
                        key.get_ref(),
                        found.type_name()
                    ),
                    span_of(value),
                )
                .label(format!("expected {expected}"))
            };
            match (key.get_ref().as_str(), found) {
                ("name", Value::String(s)) => settings.name = Some(s.clone()),
                ("description", Value::String(_)) => {}
                ("mode", Value::String(s)) => match s.as_str() {
                    "offline" => settings.mode = Mode::Offline,
                    "online" => settings.mode = Mode::Online,
                    other => {
                        let help = did_you_mean_value(other, ["offline", "online"]);
                        self.push(
                            Problem::new("setting-type", format!("graph setting `mode`: expected \"offline\" or \"online\", found \"{other}\""), span_of(value))
                                .label("unknown mode")
                                .help(help),
                        );
                    }
                },
                ("capacity", Value::Integer(n)) if *n >= 1 => settings.capacity = Some(*n as usize),
                ("capacity", _) => self.push(bad_type("a positive integer")),
                ("seed", Value::Integer(n)) if *n >= 0 => settings.seed = *n as u64,
                ("seed", _) => self.push(bad_type("a non-negative integer")),
                ("workers", Value::Integer(n)) if *n >= 0 => settings.workers = Some(*n as usize),
                ("workers", _) => self.push(bad_type("a non-negative integer")),
                ("on_interrupt", Value::String(s)) if s == "end" || s == "stop" => {
                    settings.interrupt_ends = s == "end";
                }
                ("on_interrupt", _) => self.push(bad_type("\"end\" or \"stop\"")),
                ("input", Value::String(s)) => settings.inputs.push(ParamSetting {
                    text: s.clone(),
                    span: span_of(value),
                }),
                ("input", Value::Array(items))
                    if !items.is_empty()
                        && items
                            .iter()
                            .all(|i| matches!(i.get_ref(), Value::String(_))) =>
                {
                    for item in items {
                        if let Value::String(s) = item.get_ref() {
                            settings.inputs.push(ParamSetting {
                                text: s.clone(),
                                span: span_of(item).or_else(|| span_of(value)),
                            });
                        }
                    }
                }
                ("input", _) => self.push(bad_type("\"NODE.PARAM\" or a non-empty array of them")),
                ("output", Value::String(s)) => {
                    settings.output = Some(ParamSetting {
                        text: s.clone(),
                        span: span_of(value),
                    })
                }
                ("output", _) => self.push(bad_type("\"NODE.PARAM\"")),
                ("name" | "description" | "mode", _) => self.push(bad_type("a string")),
                (other, _) => {
                    let help = did_you_mean(other, SETTINGS);
                    self.push(
                        Problem::new(
                            "unknown-setting",
                            format!("unknown graph setting `{other}`"),
                            span_of(key),
                        )
                        .label(format!("expected one of {}", SETTINGS.join(", ")))
                        .help(help),
                    );
                }
            }
        }
    }

    pub(super) fn apply_overrides(&mut self, root: &mut Node, overrides: &[Override]) {
        let Value::Table(root) = root.get_mut() else {
            return;
        };
        for o in overrides {
            let value = match Value::from_toml(&o.value, COMMAND_LINE) {
                Ok(v) => Spanned::new(COMMAND_LINE, v),
                Err(e) => {
                    self.push(Problem::new(
                        "bad-override",
                        format!("--set {}: {e}", o.text),
                        None,
                    ));
                    continue;
                }
            };
            let key = Spanned::new(COMMAND_LINE, o.key.clone());
            if o.target == "graph" {
                let graph = root
                    .entry(Spanned::new(COMMAND_LINE, "graph".to_owned()))
                    .or_insert_with(|| Spanned::new(COMMAND_LINE, Value::Table(IndexMap::new())));
                if let Value::Table(t) = graph.get_mut() {
                    t.insert(key, value);
                }
                continue;
            }
            let node = match root.get_mut("nodes").map(|n| n.get_mut()) {
                Some(Value::Table(nodes)) => nodes.get_mut(o.target.as_str()),
                _ => None,
            };
            match node.map(|n| n.get_mut()) {
                Some(Value::Table(params)) => {
                    params.insert(key, value);
                }
                _ => {
                    let names: Vec<&str> = match root.get("nodes").map(|n| n.get_ref()) {
                        Some(Value::Table(nodes)) => {
                            nodes.keys().map(|k| k.get_ref().as_str()).collect()
                        }
                        _ => Vec::new(),
                    };
                    let help = did_you_mean(&o.target, names.iter().copied());
                    self.push(
                        Problem::new(
                            "unknown-node",
                            format!("--set {}: the graph has no node `{}`", o.text, o.target),
                            None,
                        )
                        .help(help),
                    );
                }
            }
        }
    }
}
