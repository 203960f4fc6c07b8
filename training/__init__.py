"""Training of the contact FCN (docs/fcn.md); not part of the installed package."""
