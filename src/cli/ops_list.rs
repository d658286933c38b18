//! `dmdflow ops`: every operator with its ports and parameters, read from the same
//! declarations the validator checks graphs against.

use serde::Serialize;

use super::exit;
use crate::operator::params::{ParamDoc, ParamSchema};
use crate::operator::{OpSpec, PortSpec};
use crate::ops::registry;

#[derive(Serialize)]
struct OpDoc<'a> {
    name: &'a str,
    summary: &'a str,
    inputs: &'a [PortSpec],
    outputs: &'a [PortSpec],
    params: Vec<ParamDoc>,
    /// The cargo feature the operator needs and whether this build has it.
    #[serde(skip_serializing_if = "Option::is_none")]
    needs_feature: Option<FeatureDoc>,
}

#[derive(Serialize)]
struct FeatureDoc {
    feature: &'static str,
    in_this_build: bool,
}

fn doc(spec: &OpSpec) -> OpDoc<'_> {
    OpDoc {
        name: spec.name,
        summary: spec.summary,
        inputs: spec.inputs,
        outputs: spec.outputs,
        params: ParamSchema::new(spec.param_schema()).docs(),
        needs_feature: spec.needs.map(|n| FeatureDoc {
            feature: n.feature,
            in_this_build: n.enabled,
        }),
    }
}

pub fn print(name: Option<&str>, json: bool) -> anyhow::Result<u8> {
    let specs: Vec<&OpSpec> = match name {
        Some(n) => match registry::find(n) {
            Some(s) => vec![s],
            None => {
                let hint = crate::hint::did_you_mean(n, registry::all().iter().map(|s| s.name))
                    .map(|c| format!(" ({c})"))
                    .unwrap_or_default();
                eprintln!("error: no operator `{n}`{hint}");
                return Ok(exit::INVALID);
            }
        },
        None => registry::all().iter().collect(),
    };
    let docs: Vec<OpDoc> = specs.into_iter().map(doc).collect();
    if json {
        println!("{}", serde_json::to_string_pretty(&docs)?);
        return Ok(exit::OK);
    }
    for (i, d) in docs.iter().enumerate() {
        if i > 0 {
            println!();
        }
        println!("{}: {}", d.name, d.summary);
        if let Some(n) = &d.needs_feature {
            let state = if n.in_this_build {
                "built in".to_owned()
            } else {
                format!(
                    "not in this build: `cargo build --release --features {}`",
                    n.feature
                )
            };
            println!("  needs the `{}` cargo feature ({state})", n.feature);
        }
        for (title, ports) in [("inputs", d.inputs), ("outputs", d.outputs)] {
            if ports.is_empty() {
                continue;
            }
            println!("  {title}:");
            for p in ports {
                let optional = if title == "inputs" && !p.required {
                    ", optional"
                } else {
                    ""
                };
                println!("    {:<14} {}{optional}  {}", p.name, p.port_type, p.doc);
            }
        }
        if !d.params.is_empty() {
            println!("  parameters:");
            for p in &d.params {
                let default = match (&p.default, p.required) {
                    (_, true) => "required".to_owned(),
                    (Some(d), false) => format!("default {d}"),
                    (None, false) => "optional".to_owned(),
                };
                println!("    {:<14} {} ({default})  {}", p.name, p.type_name, p.doc);
            }
        }
    }
    Ok(exit::OK)
}
