//! A TOML document as a tree with a byte span on every key and value, so that every
//! diagnostic can point at the exact place in the graph file.

use std::fmt;
use std::ops::Range;

use indexmap::IndexMap;
use serde::de::{self, Deserialize, Deserializer, MapAccess, SeqAccess, Visitor};
use toml::Spanned;

/// A TOML date or time where a parameter value goes: no parameter takes one.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("dates are not supported ({0})")]
pub struct DateValue(pub String);

/// A key with the span of its text in the file.
pub type Key = Spanned<String>;

/// A value with the span of its text in the file.
pub type Node = Spanned<Value>;

/// A TOML value whose children keep their spans.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    String(String),
    Integer(i64),
    Float(f64),
    Boolean(bool),
    Array(Vec<Node>),
    Table(IndexMap<Key, Node>),
}

impl Value {
    /// The TOML type name used in diagnostics ("expected integer, found string").
    pub fn type_name(&self) -> &'static str {
        match self {
            Value::String(_) => "string",
            Value::Integer(_) => "integer",
            Value::Float(_) => "float",
            Value::Boolean(_) => "boolean",
            Value::Array(_) => "array",
            Value::Table(_) => "table",
        }
    }

    pub fn as_table(&self) -> Option<&IndexMap<Key, Node>> {
        match self {
            Value::Table(t) => Some(t),
            _ => None,
        }
    }

    /// The same value without spans, for deserializing into an operator's typed config.
    pub fn to_toml(&self) -> toml::Value {
        match self {
            Value::String(s) => toml::Value::String(s.clone()),
            Value::Integer(i) => toml::Value::Integer(*i),
            Value::Float(f) => toml::Value::Float(*f),
            Value::Boolean(b) => toml::Value::Boolean(*b),
            Value::Array(items) => {
                toml::Value::Array(items.iter().map(|v| v.get_ref().to_toml()).collect())
            }
            Value::Table(t) => toml::Value::Table(
                t.iter()
                    .map(|(k, v)| (k.get_ref().clone(), v.get_ref().to_toml()))
                    .collect(),
            ),
        }
    }

    /// A value from outside any file (a `--set` override), with an empty span at `at`.
    pub fn from_toml(value: &toml::Value, at: Range<usize>) -> Result<Value, DateValue> {
        Ok(match value {
            toml::Value::String(s) => Value::String(s.clone()),
            toml::Value::Integer(i) => Value::Integer(*i),
            toml::Value::Float(f) => Value::Float(*f),
            toml::Value::Boolean(b) => Value::Boolean(*b),
            toml::Value::Array(items) => Value::Array(
                items
                    .iter()
                    .map(|v| Ok(Spanned::new(at.clone(), Value::from_toml(v, at.clone())?)))
                    .collect::<Result<_, DateValue>>()?,
            ),
            toml::Value::Table(t) => Value::Table(
                t.iter()
                    .map(|(k, v)| {
                        Ok((
                            Spanned::new(at.clone(), k.clone()),
                            Spanned::new(at.clone(), Value::from_toml(v, at.clone())?),
                        ))
                    })
                    .collect::<Result<_, DateValue>>()?,
            ),
            toml::Value::Datetime(d) => return Err(DateValue(d.to_string())),
        })
    }
}

impl<'de> Deserialize<'de> for Value {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        deserializer.deserialize_any(ValueVisitor)
    }
}

struct ValueVisitor;

impl<'de> Visitor<'de> for ValueVisitor {
    type Value = Value;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a TOML value other than a date")
    }

    fn visit_bool<E: de::Error>(self, v: bool) -> Result<Value, E> {
        Ok(Value::Boolean(v))
    }

    fn visit_i64<E: de::Error>(self, v: i64) -> Result<Value, E> {
        Ok(Value::Integer(v))
    }

    fn visit_u64<E: de::Error>(self, v: u64) -> Result<Value, E> {
        i64::try_from(v)
            .map(Value::Integer)
            .map_err(|_| E::custom(format!("integer {v} is out of range")))
    }

    fn visit_f64<E: de::Error>(self, v: f64) -> Result<Value, E> {
        Ok(Value::Float(v))
    }

    fn visit_str<E: de::Error>(self, v: &str) -> Result<Value, E> {
        Ok(Value::String(v.to_owned()))
    }

    fn visit_string<E: de::Error>(self, v: String) -> Result<Value, E> {
        Ok(Value::String(v))
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Value, A::Error> {
        let mut items = Vec::new();
        while let Some(item) = seq.next_element::<Node>()? {
            items.push(item);
        }
        Ok(Value::Array(items))
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Value, A::Error> {
        let mut table = IndexMap::new();
        while let Some(key) = map.next_key::<Key>()? {
            let value = map.next_value::<Node>()?;
            table.insert(key, value);
        }
        Ok(Value::Table(table))
    }
}

/// A problem the TOML parser found, with its span where it has one.
pub type SyntaxError = (String, Option<Range<usize>>);

/// Parses a whole document, recovering from syntax errors where the parser can, so that
/// several problems can be reported at once. Returns the tree and each syntax error with
/// its span.
pub fn parse_document(text: &str) -> (Option<Node>, Vec<SyntaxError>) {
    let (table, parse_errors) = toml::de::DeTable::parse_recoverable(text);
    let mut errors: Vec<SyntaxError> = parse_errors
        .iter()
        .map(|e| (e.message().to_owned(), e.span()))
        .collect();
    let root = match Node::deserialize(toml::de::Deserializer::from(table)) {
        Ok(root) => Some(root),
        Err(e) => {
            errors.push((e.message().to_owned(), e.span()));
            None
        }
    };
    (root, errors)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_spans_of_nested_keys_and_values() {
        let text = "[nodes.a]\nop = \"x\"\nwidth = 3\n";
        let (root, errors) = parse_document(text);
        assert!(errors.is_empty(), "{errors:?}");
        let root = root.unwrap();
        let nodes = root.get_ref().as_table().unwrap();
        let (key, node) = nodes.get_index(0).unwrap();
        assert_eq!(key.get_ref(), "nodes");
        let a = node.get_ref().as_table().unwrap().get_index(0).unwrap();
        assert_eq!(&text[a.0.span()], "a");
        let width = a.1.get_ref().as_table().unwrap().get_index(1).unwrap();
        assert_eq!(&text[width.0.span()], "width");
        assert_eq!(&text[width.1.span()], "3");
        assert_eq!(width.1.get_ref(), &Value::Integer(3));
    }

    #[test]
    fn reports_duplicate_tables_and_keeps_going() {
        let text = "[nodes.a]\nop = \"x\"\n[nodes.a]\nop = \"y\"\n";
        let (root, errors) = parse_document(text);
        assert_eq!(errors[0].1, Some(26..27), "{errors:?}");
        assert!(root.is_some());
    }
}
