"""`mmcd-data probe` (docs/generator.md §7): the learnability probe (`learnability`), its feature
vectors (`features`) and the dataset card's `## Probe` section (`card_section`)."""
