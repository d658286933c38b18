//! Reads an operator's parameter schema (derived from its typed config struct) to check each
//! parameter's type on its own, so every ill-typed parameter is reported at once, and to
//! describe parameters for `dmdflow ops`.

use serde::Serialize;
use serde_json::Value as Json;

use crate::spanned::Value;

/// One parameter as `dmdflow ops` lists it.
/// How a parameter's value differs from its schema: what was expected and what was found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParamMismatch {
    /// `hint` is empty or a " (did you mean ...)" for a near-miss enum value.
    #[error("expected {expected}, found {found}{hint}")]
    Type {
        expected: String,
        found: String,
        hint: String,
    },
    #[error("expected an integer of at least {min}, found {found}")]
    BelowMinimum { min: f64, found: f64 },
    #[error("expected an integer of at most {max}, found {found}")]
    AboveMaximum { max: f64, found: f64 },
    #[error("item {index}: {inner}")]
    Item {
        index: usize,
        inner: Box<ParamMismatch>,
    },
}

#[derive(Debug, Clone, Serialize)]
pub struct ParamDoc {
    pub name: String,
    #[serde(rename = "type")]
    pub type_name: String,
    pub required: bool,
    /// The default as TOML text; None for required parameters.
    pub default: Option<String>,
    pub doc: String,
}

/// The parameter schema of one operator, resolved for look-ups.
pub struct ParamSchema {
    root: Json,
}

impl ParamSchema {
    pub fn new(schema: schemars::Schema) -> Self {
        ParamSchema {
            root: schema.to_value(),
        }
    }

    fn properties(&self) -> Vec<(&str, &Json)> {
        let mut props: Vec<(&str, &Json)> = self
            .root
            .get("properties")
            .and_then(Json::as_object)
            .map(|m| m.iter().map(|(k, v)| (k.as_str(), v)).collect())
            .unwrap_or_default();
        props.sort_by_key(|(k, _)| *k);
        props
    }

    pub fn names(&self) -> Vec<&str> {
        self.properties().into_iter().map(|(k, _)| k).collect()
    }

    pub fn required(&self) -> Vec<&str> {
        let mut names: Vec<&str> = self
            .root
            .get("required")
            .and_then(Json::as_array)
            .map(|a| a.iter().filter_map(Json::as_str).collect())
            .unwrap_or_default();
        names.sort_unstable();
        names
    }

    fn property(&self, name: &str) -> Option<&Json> {
        self.root
            .get("properties")?
            .get(name)
            .map(|p| self.resolve(p))
    }

    /// Follows a `$ref` into `$defs`; schemars emits one for every named type.
    fn resolve<'a>(&'a self, schema: &'a Json) -> &'a Json {
        let target = schema
            .get("$ref")
            .and_then(Json::as_str)
            .and_then(|r| r.strip_prefix("#/$defs/"))
            .and_then(|name| self.root.get("$defs")?.get(name));
        match target {
            Some(t) => self.resolve(t),
            None => match schema.get("allOf").and_then(Json::as_array) {
                // schemars wraps a documented `$ref` in a one-element allOf.
                Some(all) if all.len() == 1 => self.resolve(&all[0]),
                _ => schema,
            },
        }
    }

    /// The allowed string values of an enum-typed schema, if it is one.
    fn enum_values<'a>(&'a self, schema: &'a Json) -> Option<Vec<&'a str>> {
        if let Some(values) = schema.get("enum").and_then(Json::as_array) {
            return Some(values.iter().filter_map(Json::as_str).collect());
        }
        let variants = schema.get("oneOf").and_then(Json::as_array)?;
        let mut values = Vec::new();
        for variant in variants {
            let variant = self.resolve(variant);
            if let Some(c) = variant.get("const").and_then(Json::as_str) {
                values.push(c);
            } else {
                values.extend(self.enum_values(variant)?);
            }
        }
        Some(values)
    }

    fn types<'a>(&'a self, schema: &'a Json) -> Vec<&'a str> {
        match schema.get("type") {
            Some(Json::String(t)) => vec![t.as_str()],
            Some(Json::Array(ts)) => ts.iter().filter_map(Json::as_str).collect(),
            _ => Vec::new(),
        }
    }

    /// A short human type: `integer`, `string`, `one of "a", "b"`, `array of number`.
    pub fn describe(&self, schema: &Json) -> String {
        let schema = self.resolve(schema);
        if let Some(values) = self.enum_values(schema) {
            let quoted: Vec<String> = values.iter().map(|v| format!("\"{v}\"")).collect();
            return format!("one of {}", quoted.join(", "));
        }
        let types: Vec<&str> = self
            .types(schema)
            .into_iter()
            .filter(|t| *t != "null")
            .collect();
        match types.as_slice() {
            ["array"] => match schema.get("items") {
                Some(items) => format!("array of {}", self.describe(items)),
                None => "array".to_owned(),
            },
            ["object"] => "table".to_owned(),
            [] => "value".to_owned(),
            ts => ts.join(" or "),
        }
    }

    /// Checks one parameter value against its schema: `Err` says what was expected and what
    /// was found. Unknown names are the caller's business.
    pub fn check_value(&self, name: &str, value: &Value) -> Result<(), ParamMismatch> {
        match self.property(name) {
            Some(schema) => self.check_against(schema, value),
            None => Ok(()),
        }
    }

    fn check_against(&self, schema: &Json, value: &Value) -> Result<(), ParamMismatch> {
        let schema = self.resolve(schema);
        if let Some(values) = self.enum_values(schema) {
            return match value {
                Value::String(s) if values.contains(&s.as_str()) => Ok(()),
                Value::String(s) => {
                    let hint = crate::hint::did_you_mean_value(s, values.iter().copied())
                        .map(|c| format!(" ({c})"))
                        .unwrap_or_default();
                    Err(ParamMismatch::Type {
                        expected: self.describe(schema),
                        found: format!("\"{s}\""),
                        hint,
                    })
                }
                other => Err(ParamMismatch::Type {
                    expected: self.describe(schema),
                    found: other.type_name().to_owned(),
                    hint: String::new(),
                }),
            };
        }
        let types = self.types(schema);
        if types.is_empty() {
            return Ok(());
        }
        let fits = types.iter().any(|t| {
            matches!(
                (*t, value),
                ("integer", Value::Integer(_))
                    | ("number", Value::Integer(_) | Value::Float(_))
                    | ("string", Value::String(_))
                    | ("boolean", Value::Boolean(_))
                    | ("array", Value::Array(_))
                    | ("object", Value::Table(_))
            )
        });
        if !fits {
            return Err(ParamMismatch::Type {
                expected: self.describe(schema),
                found: describe_found(value),
                hint: String::new(),
            });
        }
        if let Value::Integer(i) = value {
            let i = *i as f64;
            if let Some(min) = schema.get("minimum").and_then(Json::as_f64)
                && i < min
            {
                return Err(ParamMismatch::BelowMinimum { min, found: i });
            }
            if let Some(max) = schema.get("maximum").and_then(Json::as_f64)
                && i > max
            {
                return Err(ParamMismatch::AboveMaximum { max, found: i });
            }
        }
        if let (Value::Array(items), Some(item_schema)) = (value, schema.get("items")) {
            for (index, item) in items.iter().enumerate() {
                self.check_against(item_schema, item.get_ref())
                    .map_err(|e| ParamMismatch::Item {
                        index,
                        inner: Box::new(e),
                    })?;
            }
        }
        Ok(())
    }

    /// Every parameter, sorted by name, for `dmdflow ops`.
    pub fn docs(&self) -> Vec<ParamDoc> {
        let required = self.required();
        self.properties()
            .into_iter()
            .map(|(name, raw)| {
                let resolved = self.resolve(raw);
                let doc = raw
                    .get("description")
                    .or_else(|| resolved.get("description"))
                    .and_then(Json::as_str)
                    .unwrap_or("")
                    .to_owned();
                let default = raw.get("default").map(json_as_toml_text);
                ParamDoc {
                    name: name.to_owned(),
                    type_name: self.describe(raw),
                    required: required.contains(&name),
                    default,
                    doc,
                }
            })
            .collect()
    }
}

fn describe_found(value: &Value) -> String {
    match value {
        Value::String(s) => format!("string \"{s}\""),
        Value::Integer(i) => format!("integer {i}"),
        Value::Float(f) => format!("float {f}"),
        Value::Boolean(b) => format!("boolean {b}"),
        other => other.type_name().to_owned(),
    }
}

fn json_as_toml_text(value: &Json) -> String {
    match value {
        Json::Null => "none".to_owned(),
        Json::String(s) => format!("\"{s}\""),
        other => other.to_string(),
    }
}
