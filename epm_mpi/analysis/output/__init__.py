"""What is made of an analysis' report: the table (:mod:`.table`), the scaling relations' predictions
(:mod:`.relations`) and every figure (:mod:`.figures`, drawn with the vocabulary of :mod:`.panels`).
"""
