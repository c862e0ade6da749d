"""DigitNav-C: a small real-image navigation benchmark with the data flow of VLN.

Houses are random graphs whose nodes show handwritten digits (scikit-learn's
8x8 digits); an instruction is a short digit sequence to follow from the start
node; each step offers the neighbours and STOP. Environments render their
images through a visual domain (a corruption and a severity, or a camera-like
affine map on the visual tokens). A small frozen policy fuses candidate tokens
with the instruction in M = 4 transformer layers and scores each candidate.
"""
