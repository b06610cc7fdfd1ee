"""placeholder"""
def attach_sensitivity(mpc, problem, s, a, res, states, inputs):
    return states, inputs
