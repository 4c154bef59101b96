//! The WGSL prelude (`prelude!()`, written by build.rs from shaders/prelude.rs) and the tests
//! that tie it to the Rust side: each `const` parsed from it by naga equals the Rust constant
//! of the same name, and no module writes a flag bit or the leaky ReLU by hand.

#[cfg(test)]
mod tests {
    use crate::ops::{linear, FAMILIES};

    const PRELUDE: &str = prelude!();

    /// The module-scope `u32` constants of a WGSL source, by name.
    fn u32_consts(src: &str) -> Vec<(String, u32)> {
        let module =
            naga::front::wgsl::parse_str(src).unwrap_or_else(|e| panic!("{}", e.emit_to_string(src)));
        module
            .constants
            .iter()
            .filter_map(|(_, c)| match module.global_expressions[c.init] {
                naga::Expression::Literal(naga::Literal::U32(v)) => Some((c.name.clone()?, v)),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn the_prelude_flags_equal_the_rust_constants() {
        let wgsl = u32_consts(PRELUDE);
        assert_eq!(wgsl.len(), linear::GEMM_FLAGS.len(), "WGSL {wgsl:?}, Rust {:?}", linear::GEMM_FLAGS);
        let mut seen = 0;
        for (name, bit) in linear::GEMM_FLAGS {
            let Some((_, w)) = wgsl.iter().find(|(n, _)| n == name) else {
                panic!("{name} is not in the WGSL prelude");
            };
            assert_eq!(*w, bit, "{name}: {w} in WGSL, {bit} in Rust");
            assert!(bit.is_power_of_two() && seen & bit == 0, "{name} = {bit} is not a bit of its own");
            seen |= bit;
        }
    }

    #[test]
    fn no_module_writes_a_flag_bit_or_the_leaky_relu_by_hand() {
        for fam in FAMILIES {
            let dense = fam.name.starts_with("linear");
            if dense {
                assert!(fam.source.starts_with(PRELUDE), "{} does not start with the prelude", fam.name);
            }
            let own = fam.source.strip_prefix(PRELUDE).unwrap_or(fam.source);
            for (k, line) in own.lines().enumerate() {
                let code = line.split("//").next().unwrap_or("");
                let flag_literal =
                    code.split("flags & ").skip(1).any(|rest| rest.starts_with(|c: char| c.is_ascii_digit()));
                assert!(!(dense && flag_literal), "{}, line {}: a flag bit by hand: {line}", fam.name, k + 1);
                let lrelu = code.contains("slope") && (code.contains("select(") || code.contains("> 0.0"));
                assert!(
                    !lrelu,
                    "{}, line {}: the leaky ReLU by hand (use the prelude's): {line}",
                    fam.name,
                    k + 1
                );
            }
        }
    }
}
