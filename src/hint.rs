//! "Did you mean" suggestions for near-miss names (graph files, parameters, operators).

/// The candidate closest to `wrong`, if any is close enough to be a plausible typo: a few
/// edits away (transpositions count as one), or sharing most of its characters in order.
pub fn closest<'a>(wrong: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    candidates
        .into_iter()
        .filter_map(|c| {
            let edits = strsim::damerau_levenshtein(wrong, c);
            let similarity = strsim::jaro_winkler(wrong, c);
            let allowed = (c.chars().count() / 3).max(1);
            (edits <= allowed || similarity >= 0.88).then_some((edits, similarity, c))
        })
        .min_by(|a, b| a.0.cmp(&b.0).then(b.1.total_cmp(&a.1)))
        .map(|(_, _, c)| c)
}

/// "did you mean `name`?" for a near-miss name (a key, node, port or parameter).
pub fn did_you_mean<'a>(
    wrong: &str,
    candidates: impl IntoIterator<Item = &'a str>,
) -> Option<String> {
    closest(wrong, candidates).map(|c| format!("did you mean `{c}`?"))
}

/// "did you mean \"value\"?" for a near-miss string value (a mode, a policy).
pub fn did_you_mean_value<'a>(
    wrong: &str,
    candidates: impl IntoIterator<Item = &'a str>,
) -> Option<String> {
    closest(wrong, candidates).map(|c| format!("did you mean \"{c}\"?"))
}

#[cfg(test)]
mod tests {
    use super::{closest, did_you_mean, did_you_mean_value};

    #[test]
    fn suggestions_quote_names_and_values_differently() {
        assert_eq!(
            did_you_mean("imgs", ["images", "poses"]).as_deref(),
            Some("did you mean `images`?")
        );
        assert_eq!(
            did_you_mean_value("onlin", ["offline", "online"]).as_deref(),
            Some("did you mean \"online\"?")
        );
        assert_eq!(did_you_mean("zzzz", ["images"]), None);
    }

    #[test]
    fn suggests_near_misses_only() {
        assert_eq!(closest("decod", ["decode", "mcap-source"]), Some("decode"));
        assert_eq!(closest("scr", ["src", "sink"]), Some("src"));
        assert_eq!(closest("zzz", ["decode", "mcap-source"]), None);
        assert_eq!(closest("widht", ["width", "height"]), Some("width"));
    }
}
