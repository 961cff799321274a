//! Evaluation: absolute trajectory error with evo-compatible association and Umeyama alignment.
