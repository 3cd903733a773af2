description: All action tokens, then all observation tokens a_1..a_n, o_1..o_n.
params: {}
