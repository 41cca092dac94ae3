"""The model checks of a fit: registered check functions and their joint form."""
