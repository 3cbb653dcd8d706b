"""What a map answers: text and image queries, disambiguation, navigation, re-localization."""
