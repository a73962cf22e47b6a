"""dmarl.log"""
