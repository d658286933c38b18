//! The `[graph] input` and `output` settings: the parameters a bulk run sets per input.

use super::*;

impl Validator {
    /// Resolves `input` and `output` to parameters that exist; with `self.bulk`, both must
    /// be given.
    pub(super) fn bulk_settings(&mut self, nodes: &[NodeEntry], settings: &Settings) -> BulkParams {
        let mut resolve = |setting: &ParamSetting, which: &str| -> Option<ParamRef> {
            let Some((node, param)) = setting.text.split_once('.') else {
                self.push(
                    Problem::new(
                        "bulk-setting",
                        format!(
                            "graph setting `{which}`: `{}` is not of the form \"NODE.PARAM\"",
                            setting.text
                        ),
                        setting.span.clone(),
                    )
                    .label("expected \"NODE.PARAM\""),
                );
                return None;
            };
            let Some((_, op, _)) = nodes.iter().find(|(k, _, _)| k.get_ref() == node) else {
                let help = did_you_mean(node, nodes.iter().map(|(k, _, _)| k.get_ref().as_str()));
                self.push(
                    Problem::new(
                        "bulk-setting",
                        format!("graph setting `{which}`: the graph has no node `{node}`"),
                        setting.span.clone(),
                    )
                    .label("no such node")
                    .help(help),
                );
                return None;
            };
            let op = (*op)?;
            let schema = ParamSchema::new(op.param_schema());
            let known = schema.names();
            if !known.contains(&param) {
                let help = did_you_mean(param, known.iter().copied());
                self.push(
                    Problem::new(
                        "bulk-setting",
                        format!(
                            "graph setting `{which}`: operator `{}` of node `{node}` has no parameter `{param}`",
                            op.name
                        ),
                        setting.span.clone(),
                    )
                    .label(format!("parameters of `{}`: {}", op.name, known.join(", ")))
                    .node(node)
                    .help(help),
                );
                return None;
            }
            Some(ParamRef {
                node: node.to_owned(),
                param: param.to_owned(),
            })
        };
        let inputs: Vec<ParamRef> = settings
            .inputs
            .iter()
            .filter_map(|s| resolve(s, "input"))
            .collect();
        let output = settings.output.as_ref().and_then(|s| resolve(s, "output"));
        if self.bulk {
            let span = settings.table_span.clone().or(Some(0..0));
            if settings.inputs.is_empty() {
                self.push(
                    Problem::new(
                        "bulk-setting",
                        "a run over --inputs needs the graph to name its input parameter",
                        span.clone(),
                    )
                    .label("no `input` setting in [graph]")
                    .help(Some(
                        "add input = \"NODE.PARAM\" to [graph], e.g. input = \"log.paths\" (see schemas/graph-format.md)".into(),
                    )),
                );
            }
            if settings.output.is_none() {
                self.push(
                    Problem::new(
                        "bulk-setting",
                        "a run over --inputs needs the graph to name its output parameter",
                        span,
                    )
                    .label("no `output` setting in [graph]")
                    .help(Some(
                        "add output = \"NODE.PARAM\" to [graph], e.g. output = \"shards.path\" (see schemas/graph-format.md)".into(),
                    )),
                );
            }
        }
        BulkParams { inputs, output }
    }
}
