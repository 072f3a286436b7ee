"""The wire contract both sides import: keys, messages, signing, transport rules, stop ramps."""
